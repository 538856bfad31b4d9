"""Still-image frame codecs: JPEG (lossy RGB) and PNG (lossless RGB, masks, mono)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import cv2
import numpy as np

from datasets4d.codecs.base import (
    CodecError,
    FrameCodec,
    as_array,
    check_int,
    image_bytes,
    imdecode,
    imencode,
    shape_str,
)

# RGB(A) <-> OpenCV's BGR(A), by channel count.
_TO_CV = {3: cv2.COLOR_RGB2BGR, 4: cv2.COLOR_RGBA2BGRA}
_FROM_CV = {3: cv2.COLOR_BGR2RGB, 4: cv2.COLOR_BGRA2RGBA}


def _to_cv(img: np.ndarray) -> np.ndarray:
    """RGB(A) -> BGR(A) for OpenCV; 2-D arrays pass through."""
    return img if img.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(img), _TO_CV[img.shape[2]])


def _from_cv(img: np.ndarray) -> np.ndarray:
    """BGR(A) -> RGB(A), in place on the freshly decoded buffer; 2-D arrays pass through."""
    return img if img.ndim == 2 else cv2.cvtColor(img, _FROM_CV[img.shape[2]], dst=img)


@dataclass(frozen=True)
class JpegCodec(FrameCodec):
    """Lossy JPEG of uint8 RGB HxWx3 (or mono HxW) frames, via OpenCV (libjpeg-turbo).

    Error bound: none in absolute terms (``max_error = None``); quality 90 gives
    a PSNR of 43.5-44 dB on the real 640x480 indoor test frames (tests assert >= 40 dB).
    Corrupt input detected: bad signature, truncation, undecodable headers; bit
    flips inside the entropy-coded data can decode to a damaged image unnoticed.
    """

    quality: int = 90
    name: ClassVar[str] = "jpeg"
    max_error: ClassVar[float | None] = None

    def __post_init__(self) -> None:
        check_int(self.name, "quality", self.quality, 1, 100)

    def encode(self, arr: Any) -> bytes:
        """uint8 HxWx3 RGB (or HxW) -> JPEG bytes."""
        img = as_array(self.name, arr)
        if img.dtype != np.uint8 or not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
            raise CodecError(f"{self.name}: expected uint8 HxWx3 RGB or HxW, got {shape_str(img)}")
        return imencode(self.name, ".jpg", _to_cv(img), [cv2.IMWRITE_JPEG_QUALITY, self.quality])

    def decode(self, data: Any) -> np.ndarray:
        """JPEG bytes -> uint8 HxWx3 RGB (HxW for a mono JPEG)."""
        buf = image_bytes(self.name, ".jpg", data)
        mode = cv2.IMREAD_GRAYSCALE if _jpeg_components(self.name, buf) == 1 else cv2.IMREAD_COLOR_RGB
        return imdecode(self.name, ".jpg", buf, mode)


# JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic): they carry the component count.
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_components(codec: str, buf: np.ndarray) -> int:
    """The number of colour components in a JPEG's frame header (1 = mono), walking the marker segments."""
    pos, size = 2, buf.size
    while pos + 4 <= size:
        if buf[pos] != 0xFF:
            break
        marker = int(buf[pos + 1])
        length = int(buf[pos + 2]) << 8 | int(buf[pos + 3])
        if marker in _SOF:
            if pos + 10 > size:
                break
            return int(buf[pos + 9])
        pos += 2 + length
    raise CodecError(f"{codec}: corrupt JPEG (no frame header)")


@dataclass(frozen=True)
class PngCodec(FrameCodec):
    """Lossless PNG of uint8/uint16 frames: RGB HxWx3, RGBA HxWx4, or HxW (masks, mono).

    Error bound: exact (``max_error = 0``). ``level`` is the zlib level 0-9
    (1 = fast, the default: decode speed barely depends on it).
    """

    level: int = 1
    name: ClassVar[str] = "png"
    max_error: ClassVar[float | None] = 0.0

    def __post_init__(self) -> None:
        check_int(self.name, "level", self.level, 0, 9)

    def encode(self, arr: Any) -> bytes:
        """uint8/uint16 HxW, HxWx3 (RGB) or HxWx4 (RGBA) -> PNG bytes."""
        img = as_array(self.name, arr)
        if img.dtype == np.bool_:
            raise CodecError(f"{self.name}: bool masks must be cast to uint8 first (got {shape_str(img)})")
        if img.dtype not in (np.uint8, np.uint16) or not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] in (3, 4))):
            raise CodecError(f"{self.name}: expected uint8/uint16 HxW, HxWx3 or HxWx4, got {shape_str(img)}")
        return imencode(self.name, ".png", _to_cv(img), [cv2.IMWRITE_PNG_COMPRESSION, self.level])

    def decode(self, data: Any) -> np.ndarray:
        """PNG bytes -> the encoded array (same dtype and shape)."""
        return _from_cv(imdecode(self.name, ".png", data, cv2.IMREAD_UNCHANGED))
