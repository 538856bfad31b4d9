"""Pictures of 4D quantities: colour-coded optical flow and 8-bit depth (for reports, views, exports)."""

from __future__ import annotations

import numpy as np

#: Depth range of the 8-bit depth encoding (RynnWorld-4D clips depth to [0, 5] m).
DEPTH_MAX_M = 5.0


def _colour_wheel() -> np.ndarray:
    """The optical-flow colour wheel of Baker et al. (Middlebury): 55 hues, red → yellow → … → magenta."""
    segments = [
        (15, (255, 0, 0), (255, 255, 0)),
        (6, (255, 255, 0), (0, 255, 0)),
        (4, (0, 255, 0), (0, 255, 255)),
        (11, (0, 255, 255), (0, 0, 255)),
        (13, (0, 0, 255), (255, 0, 255)),
        (6, (255, 0, 255), (255, 0, 0)),
    ]
    rows = []
    for n, a, b in segments:
        t = np.arange(n)[:, None] / n
        rows.append((1 - t) * np.array(a) + t * np.array(b))
    return np.concatenate(rows) / 255.0


WHEEL = _colour_wheel()


def flow_to_rgb(flow: np.ndarray, max_magnitude: float | None = None) -> np.ndarray:
    """HxWx2 flow (px, NaN = invalid) -> HxWx3 uint8: hue = direction, saturation = magnitude.

    Magnitudes are divided by `max_magnitude` (default: the frame's 99th-percentile valid
    magnitude, so a few fast pixels do not wash the rest out); a fixed value keeps colours
    comparable across frames. Invalid pixels are black.
    """
    f = np.asarray(flow, np.float32)
    u, v = f[..., 0], f[..., 1]
    valid = np.isfinite(u) & np.isfinite(v)
    u, v = np.where(valid, u, 0), np.where(valid, v, 0)
    mag = np.hypot(u, v)
    scale = max_magnitude if max_magnitude else (float(np.percentile(mag[valid], 99)) if valid.any() else 1.0)
    r = np.clip(mag / max(scale, 1e-9), 0, 1)
    angle = np.arctan2(-v, -u) / np.pi  # [-1, 1]
    pos = (angle + 1) / 2 * (len(WHEEL) - 1)
    i0 = np.floor(pos).astype(int)
    i1 = (i0 + 1) % len(WHEEL)
    w = (pos - i0)[..., None]
    colour = (1 - w) * WHEEL[i0] + w * WHEEL[i1]
    colour = 1 - r[..., None] * (1 - colour)  # white at zero motion, saturated at max_magnitude
    out = (colour * 255).round().astype(np.uint8)
    out[~valid] = 0
    return out


def depth_to_u8(depth: np.ndarray, max_m: float = DEPTH_MAX_M) -> np.ndarray:
    """Metres -> uint8 linear over [0, max_m] (0 = invalid or 0 m, 255 = max_m or beyond)."""
    d = np.nan_to_num(np.asarray(depth, np.float32), nan=0.0, posinf=max_m, neginf=0.0)
    return np.clip(np.round(d / max_m * 255.0), 0, 255).astype(np.uint8)


def u8_to_depth(values: np.ndarray, max_m: float = DEPTH_MAX_M) -> np.ndarray:
    """Inverse of depth_to_u8 (to the quantisation step max_m / 255)."""
    return np.asarray(values, np.float32) * (max_m / 255.0)


def depth_to_rgb(depth: np.ndarray, max_m: float | None = None) -> np.ndarray:
    """A viewable colour image of a depth map (near = bright yellow, far = dark blue; invalid black)."""
    d = np.asarray(depth, np.float32)
    valid = np.isfinite(d) & (d > 0)
    if not valid.any():
        return np.zeros((*d.shape, 3), np.uint8)
    lo = float(d[valid].min())
    hi = max_m if max_m else float(np.percentile(d[valid], 99))
    t = np.clip((np.where(valid, d, hi) - lo) / max(hi - lo, 1e-6), 0, 1)
    stops = np.array([[253, 231, 37], [94, 201, 98], [33, 145, 140], [59, 82, 139], [68, 1, 84]], np.float64)
    pos = t * (len(stops) - 1)
    i0 = np.minimum(np.floor(pos).astype(int), len(stops) - 2)
    w = (pos - i0)[..., None]
    out = ((1 - w) * stops[i0] + w * stops[i0 + 1]).round().astype(np.uint8)
    out[~valid] = 0
    return out
