"""Rigid-body geometry shared by sources, annotators and views: quaternions, transforms, unprojection.

Conventions (FORMAT.md): quaternions are (x, y, z, w); poses are 4x4 camera-to-world; cameras follow
OpenCV (x right, y down, z forward); depth is metres along z.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np


def quat_to_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    """3x3 rotation of a quaternion (x, y, z, w), normalised first; ValueError for a zero quaternion."""
    q = np.array([w, x, y, z], np.float64)
    n = np.linalg.norm(q)
    if n == 0 or not np.isfinite(n):
        raise ValueError("zero or non-finite quaternion")
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(x, y, z, w) of a rotation matrix, with w >= 0."""
    m = np.asarray(R, np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def rigid(rotation: np.ndarray, translation: Sequence[float]) -> np.ndarray:
    """4x4 rigid transform from a 3x3 rotation and a translation."""
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = translation
    return T


def pose_from_quat(translation: Sequence[float], quat_xyzw: Sequence[float]) -> np.ndarray:
    """4x4 transform from a translation and a quaternion (x, y, z, w), e.g. a TUM pose row."""
    return rigid(quat_to_matrix(*[float(c) for c in quat_xyzw]), translation)


def pixel_grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates (u, v), each HxW float64."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return u, v


def unproject(depth: np.ndarray, K: np.ndarray, u: np.ndarray | None = None, v: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame points D K^-1 [u, v, 1] (HxWx3 float64); NaN where depth <= 0 or not finite."""
    if u is None or v is None:
        u, v = pixel_grid(*depth.shape[:2])
    z = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan).astype(np.float64)
    K = np.asarray(K, np.float64)
    x = (u - K[0, 2] - K[0, 1] * (v - K[1, 2]) / K[1, 1]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return np.stack([x * z, y * z, z], axis=-1)
