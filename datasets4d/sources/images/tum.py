"""The TUM RGB-D layout: ``rgb.txt`` (+ ``depth.txt``, ``groundtruth.txt``), associated by time.

Each colour frame is associated with the depth image and the ground-truth pose nearest in
time within a tolerance (0.02 s, as TUM's associate.py); frames lacking a match are dropped
and counted. Depth units per metre default to 5000.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from datasets4d.errors import SourceError
from datasets4d.sources.images.layouts import FrameSpec, SequenceSpec
from datasets4d.util.geometry import pose_from_quat

log = logging.getLogger("datasets4d.sources.images")

#: TUM's associate.py default: colour, depth and pose samples further apart than this do not match.
DEFAULT_TOLERANCE_S = 0.02


def read_list(path: Path, min_cols: int) -> list[list[str]]:
    """Rows of a whitespace-separated text list (TUM rgb.txt, groundtruth.txt), comments skipped."""
    rows = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) < min_cols:
            raise SourceError(f"{path}: line {i}: expected {min_cols} columns, got {len(parts)}")
        rows.append(parts)
    return rows


def associate(a: np.ndarray, b: np.ndarray, tolerance: float, unique: bool) -> np.ndarray:
    """For each time in `a`, the index of the nearest time in `b` within `tolerance`, or -1.

    With `unique`, each `b` sample is used at most once, greedily by smallest time
    difference (as TUM's associate.py does); otherwise the nearest is taken (high-rate
    ground truth, where neighbours may share a sample).
    """
    out = np.full(len(a), -1, np.int64)
    if len(a) == 0 or len(b) == 0:
        return out
    order = np.argsort(b, kind="stable")
    bs = b[order]
    pos = np.searchsorted(bs, a)
    cands = []
    for i, p in enumerate(pos):
        for j in (p - 1, p):
            if 0 <= j < len(bs):
                d = abs(a[i] - bs[j])
                if d <= tolerance:
                    cands.append((d, i, j))
    if not unique:
        cands.sort()
        for _, i, j in cands:
            if out[i] < 0:
                out[i] = order[j]
        return out
    used = set()
    for _, i, j in sorted(cands):
        if out[i] < 0 and j not in used:
            out[i] = order[j]
            used.add(j)
    return out


def _tum_pose(path: Path, row: np.ndarray) -> np.ndarray:
    try:
        return pose_from_quat(row[1:4], row[4:8])
    except ValueError as e:
        raise SourceError(f"{path}: pose at t={row[0]:.6f}: {e}") from None


def parse_tum(folder: Path, tolerance: float, depth_scale: float | None) -> SequenceSpec:
    """A TUM RGB-D folder: colour frames with their associated depth and pose (unmatched ones dropped)."""
    rgb_rows = read_list(folder / "rgb.txt", 2)
    files = [folder / "rgb.txt"]
    rgb_t = np.array([float(r[0]) for r in rgb_rows])
    keep = np.ones(len(rgb_rows), bool)
    assoc: dict[str, Any] = {"rgb_frames": len(rgb_rows), "tolerance_s": tolerance}
    depth_idx = pose_idx = None
    if (folder / "depth.txt").is_file():
        depth_rows = read_list(folder / "depth.txt", 2)
        files.append(folder / "depth.txt")
        depth_t = np.array([float(r[0]) for r in depth_rows])
        depth_idx = associate(rgb_t, depth_t, tolerance, unique=True)
        assoc["without_depth"] = int((depth_idx < 0).sum())
        keep &= depth_idx >= 0
        if keep.any():
            assoc["max_dt_depth_s"] = float(np.abs(rgb_t[keep] - depth_t[depth_idx[keep]]).max())
    if (folder / "groundtruth.txt").is_file():
        gt_rows = read_list(folder / "groundtruth.txt", 8)
        files.append(folder / "groundtruth.txt")
        gt = np.array([[float(x) for x in r[:8]] for r in gt_rows])
        pose_idx = associate(rgb_t, gt[:, 0], tolerance, unique=False)
        assoc["without_pose"] = int((pose_idx < 0).sum())
        with_pose = keep & (pose_idx >= 0)
        if with_pose.any():
            assoc["max_dt_pose_s"] = float(np.abs(rgb_t[with_pose] - gt[pose_idx[with_pose], 0]).max())
        keep &= pose_idx >= 0
    assoc["kept"] = int(keep.sum())
    dropped = len(rgb_rows) - assoc["kept"]
    if dropped:
        log.warning(
            "%s: %d of %d colour frames have no depth/pose within %g s and are dropped",
            folder,
            dropped,
            len(rgb_rows),
            tolerance,
        )
    frames = []
    t0 = rgb_t[keep][0] if keep.any() else 0.0
    for i in np.flatnonzero(keep):
        rgb_path = folder / rgb_rows[i][1]
        d = str(folder / depth_rows[depth_idx[i]][1]) if depth_idx is not None else None
        pose = _tum_pose(folder / "groundtruth.txt", gt[pose_idx[i]]) if pose_idx is not None else None
        frames.append(FrameSpec(str(rgb_path), float(rgb_t[i] - t0), d, pose))
        files.append(rgb_path)
        if d:
            files.append(Path(d))
    meta = {"association": assoc, "time_origin_s": float(t0)}
    return SequenceSpec(folder.name, folder, "tum", frames, depth_scale or 5000.0, files, meta)
