"""Depth frame codec: metres as lossless 16-bit PNG of millimetres."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import cv2
import numpy as np

from datasets4d.codecs.base import CodecError, FrameCodec, as_array, check_int, imdecode, imencode, shape_str

MAX_MM = 65535


@dataclass(frozen=True)
class Depth16Codec(FrameCodec):
    """Float32 HxW depth in metres, stored as a 16-bit PNG of uint16 millimetres (0 = invalid).

    Encode: 0, negative, NaN and +-inf are invalid -> 0; valid depth is rounded
    to the nearest mm and clipped to [1 mm, 65.535 m], so the valid mask is kept
    exactly (depth under 0.5 mm becomes 1 mm, depth over 65.535 m becomes 65.535 m).
    A uint16 array is taken as millimetres already and stored as is (lossless).
    Decode: float32 metres, 0.0 where invalid.

    Error bound: ``max_error = 0.0005`` m for valid depth in [0.5 mm, 65.5355 m].
    """

    level: int = 1
    name: ClassVar[str] = "depth16"
    max_error: ClassVar[float | None] = 0.0005

    def __post_init__(self) -> None:
        check_int(self.name, "level", self.level, 0, 9)

    def to_mm(self, arr: Any) -> np.ndarray:
        """Depth in metres (float) or millimetres (uint16) HxW -> the uint16 mm that get stored."""
        depth = as_array(self.name, arr)
        if depth.ndim != 2 or not (depth.dtype == np.uint16 or np.issubdtype(depth.dtype, np.floating)):
            raise CodecError(f"{self.name}: expected float HxW metres or uint16 HxW mm, got {shape_str(depth)}")
        if depth.dtype == np.uint16:
            return depth
        mm = depth.astype(np.float64) * 1000.0
        with np.errstate(invalid="ignore"):
            valid = np.isfinite(mm) & (mm > 0)
        np.clip(np.rint(mm, out=mm, where=valid), 1, MAX_MM, out=mm, where=valid)
        return np.where(valid, mm, 0).astype(np.uint16)

    def encode(self, arr: Any) -> bytes:
        """Float HxW metres (or uint16 mm) -> 16-bit PNG bytes."""
        return imencode(self.name, ".png", self.to_mm(arr), [cv2.IMWRITE_PNG_COMPRESSION, self.level])

    def decode_mm(self, data: Any) -> np.ndarray:
        """PNG bytes -> the stored uint16 HxW millimetres (0 = invalid)."""
        mm = imdecode(self.name, ".png", data)
        if mm.dtype != np.uint16 or mm.ndim != 2:
            raise CodecError(f"{self.name}: expected a 16-bit single-channel PNG, got {shape_str(mm)}")
        return mm

    def decode(self, data: Any) -> np.ndarray:
        """PNG bytes -> float32 HxW metres, 0.0 where invalid."""
        return self.decode_mm(data).astype(np.float32) / np.float32(1000.0)
