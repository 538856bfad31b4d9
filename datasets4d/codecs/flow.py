"""Optical-flow frame codec: KITTI-style 16-bit 3-channel PNG."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import cv2
import numpy as np

from datasets4d.codecs.base import CodecError, FrameCodec, as_array, check_int, imdecode, imencode, shape_str

SCALE = 64.0
OFFSET = 2.0**15
MAX_FLOW = 511.0


@dataclass(frozen=True)
class Flow16Codec(FrameCodec):
    """Float32 HxWx2 forward flow (u, v) in pixels, NaN = invalid, as a KITTI flow PNG.

    The file is exactly KITTI's format (readable by its devkit): 16-bit RGB with
    R = u*64 + 2^15, G = v*64 + 2^15 (rounded to nearest), B = valid (1/0).
    A pixel is invalid when u or v is not finite, or where the optional ``valid``
    mask is False; flow is clipped to +-511 px.  Decode gives float32 HxWx2 with
    NaN in both channels where invalid (any non-zero B counts as valid).

    Error bound: ``max_error = 1/128`` px for |u|, |v| <= 511; the valid mask is exact.
    """

    level: int = 1
    name: ClassVar[str] = "flow16"
    max_error: ClassVar[float | None] = 1.0 / 128.0

    def __post_init__(self) -> None:
        check_int(self.name, "level", self.level, 0, 9)

    def encode(self, arr: Any, valid: Any = None) -> bytes:
        """Float HxWx2 flow (+ optional bool HxW valid mask) -> 16-bit PNG bytes."""
        flow = as_array(self.name, arr)
        if flow.ndim != 3 or flow.shape[2] != 2 or not np.issubdtype(flow.dtype, np.floating):
            raise CodecError(f"{self.name}: expected float HxWx2 flow, got {shape_str(flow)}")
        ok = np.isfinite(flow).all(axis=2)
        if valid is not None:
            mask = as_array(self.name, valid)
            if mask.shape != flow.shape[:2]:
                raise CodecError(f"{self.name}: valid mask {shape_str(mask)} does not match flow {shape_str(flow)}")
            ok &= mask.astype(bool)
        stored = np.clip(flow.astype(np.float64), -MAX_FLOW, MAX_FLOW) * SCALE + OFFSET
        img = np.empty(flow.shape[:2] + (3,), np.uint16)  # OpenCV order: B, G, R = valid, v, u
        img[..., 0] = ok
        img[..., 1] = np.where(ok, np.rint(stored[..., 1]), OFFSET)
        img[..., 2] = np.where(ok, np.rint(stored[..., 0]), OFFSET)
        return imencode(self.name, ".png", img, [cv2.IMWRITE_PNG_COMPRESSION, self.level])

    def decode(self, data: Any) -> np.ndarray:
        """PNG bytes -> float32 HxWx2 flow, NaN where invalid."""
        img = imdecode(self.name, ".png", data)
        if img.dtype != np.uint16 or img.ndim != 3 or img.shape[2] != 3:
            raise CodecError(f"{self.name}: expected a 16-bit 3-channel PNG, got {shape_str(img)}")
        flow = img[..., 2:0:-1].astype(np.float32)  # R, G = u, v
        flow -= np.float32(OFFSET)
        flow /= np.float32(SCALE)
        flow[img[..., 0] == 0] = np.nan
        return flow
