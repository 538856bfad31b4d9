"""Decoding one frame's image files: colour (8/16-bit grey, RGB, RGBA) and depth (16-bit units or float metres)."""

from __future__ import annotations

import os

import cv2
import numpy as np

from datasets4d.errors import SourceError


def read_rgb(path: str) -> np.ndarray:
    """uint8 HxWx3 RGB from an image file (grey, alpha and 16-bit converted); SourceError if unreadable."""
    if path.lower().endswith((".jpg", ".jpeg")):
        return _read_jpeg(path)
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SourceError(f"{path}: cannot decode image ({_size(path)} bytes; truncated or not an image?)")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise SourceError(
            f"{path}: unsupported pixel format {img.dtype} with {1 if img.ndim == 2 else img.shape[2]} channel(s) "
            "(need 8/16-bit grey, RGB or RGBA)"
        )
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    if img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    raise SourceError(f"{path}: unsupported pixel format: {img.shape[2]} channels")


def _read_jpeg(path: str) -> np.ndarray:
    data = _read_bytes(path)
    # libjpeg decodes a cut file without error (grey below the cut): require the end-of-image marker
    if data[:2].tobytes() != b"\xff\xd8" or b"\xff\xd9" not in data[-1024:].tobytes():
        raise SourceError(f"{path}: truncated or not a JPEG (no start/end-of-image marker; {len(data)} bytes)")
    img = cv2.imdecode(data, cv2.IMREAD_COLOR_RGB)
    if img is None:
        raise SourceError(f"{path}: cannot decode image ({len(data)} bytes; corrupt JPEG?)")
    return img


def read_depth(path: str, units_per_metre: float) -> np.ndarray:
    """float32 HxW metres from a 16-bit depth image (value / units_per_metre) or a float image in metres."""
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SourceError(f"{path}: cannot decode depth image ({_size(path)} bytes)")
    if img.ndim != 2:
        raise SourceError(f"{path}: depth must be single-channel, got {img.shape[2]} channels")
    if img.dtype == np.uint16:
        return img.astype(np.float32) / np.float32(units_per_metre)
    if img.dtype == np.float32:
        return np.nan_to_num(img, nan=0.0, posinf=0.0, neginf=0.0)
    raise SourceError(f"{path}: unsupported depth pixel format {img.dtype} (need uint16 or float32)")


def _read_bytes(path: str) -> np.ndarray:
    try:
        return np.fromfile(path, np.uint8)
    except OSError as e:
        raise SourceError(f"{path}: cannot read: {e.strerror or e}") from None


def _size(path: str) -> int:
    try:
        return os.path.getsize(path)
    except OSError:
        return -1
