"""Image pixels of ROS and Foxglove messages: raw encodings, jpeg/png and compressedDepth.

Colour decodes to HxWx3 uint8 RGB, depth to HxW float32 metres (0 = invalid).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from datasets4d.errors import SourceError


class UnsupportedEncoding(SourceError):
    """An image topic uses a pixel encoding or compression this converter cannot decode."""


#: Encodings of sensor_msgs/Image read as colour (-> RGB uint8) and as depth (-> metres).
COLOUR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "8uc1", "8uc3")
DEPTH_ENCODINGS = ("16uc1", "32fc1")

#: compressed_depth_image_transport puts this header before the PNG: int32 format, float32 depthParam[2].
COMPRESSED_DEPTH_HEADER = 12


def unsupported_pixel_encoding(encoding: str) -> UnsupportedEncoding:
    """The error for a raw image encoding that is neither a colour nor a depth encoding above."""
    supported = ", ".join(COLOUR_ENCODINGS + DEPTH_ENCODINGS)
    return UnsupportedEncoding(f"pixel encoding {encoding!r} is not supported (supported: {supported})")


def is_supported_pixel_encoding(encoding: str) -> bool:
    """Whether a raw image encoding decodes here (case-insensitive)."""
    return encoding.lower() in COLOUR_ENCODINGS + DEPTH_ENCODINGS


def is_depth_encoding(encoding: str) -> bool:
    """Whether an Image encoding or CompressedImage format carries depth."""
    enc = encoding.lower()
    return enc in DEPTH_ENCODINGS or "compresseddepth" in enc.replace(" ", "")


def as_bytes(data: Any) -> np.ndarray:
    """A message's byte field (numpy array, bytes, list of ints) as a flat uint8 array."""
    if isinstance(data, np.ndarray):
        return data.view(np.uint8).ravel()
    return np.frombuffer(bytes(data), np.uint8)


def decode_raw_image(
    encoding: str, height: int, width: int, step: int, data: Any, bigendian: bool = False
) -> np.ndarray:
    """sensor_msgs/Image (or foxglove.RawImage) pixels -> RGB uint8 or depth float32 metres.

    16UC1 is depth in millimetres, 32FC1 depth in metres (NaN/inf/negative -> 0 = invalid).
    Row padding (step > width * bytes per pixel) is dropped.
    """
    enc = encoding.lower()
    buf = as_bytes(data)
    if enc in ("rgb8", "bgr8", "8uc3"):
        img = _rows(buf, height, width, step, 3, np.uint8, bigendian)
        return np.ascontiguousarray(img if enc == "rgb8" else img[..., ::-1])
    if enc in ("rgba8", "bgra8"):
        img = _rows(buf, height, width, step, 4, np.uint8, bigendian)
        return np.ascontiguousarray(img[..., :3] if enc == "rgba8" else img[..., 2::-1])
    if enc in ("mono8", "8uc1"):
        img = _rows(buf, height, width, step, 1, np.uint8, bigendian)
        return np.repeat(img[..., None], 3, axis=2)
    if enc == "16uc1":
        mm = _rows(buf, height, width, step, 1, np.uint16, bigendian)
        return mm.astype(np.float32) / np.float32(1000.0)
    if enc == "32fc1":
        m = _rows(buf, height, width, step, 1, np.float32, bigendian).astype(np.float32)
        return np.where(np.isfinite(m) & (m > 0), m, np.float32(0)).astype(np.float32)
    raise unsupported_pixel_encoding(encoding)


def _rows(buf: np.ndarray, height: int, width: int, step: int, channels: int, dtype, bigendian: bool) -> np.ndarray:
    dt = np.dtype(dtype).newbyteorder(">" if bigendian else "<")
    row_bytes = width * channels * dt.itemsize
    step = step or row_bytes
    if step < row_bytes or buf.size < step * (height - 1) + row_bytes:
        raise SourceError(f"image data too short: {buf.size} bytes for {width}x{height}, step {step}")
    if buf.size < step * height:  # last row without its padding
        buf = np.concatenate([buf, np.zeros(step * height - buf.size, np.uint8)])
    rows = buf[: step * height].reshape(height, step)[:, :row_bytes]
    img = np.ascontiguousarray(rows).view(dt).reshape(height, width, channels)
    img = img.astype(dt.newbyteorder("="), copy=False)
    return img[..., 0] if channels == 1 else img


def decode_compressed_image(fmt: str, data: Any) -> np.ndarray:
    """sensor_msgs/CompressedImage -> RGB uint8 (jpeg, png) or depth float32 m (compressedDepth).

    `fmt` is image_transport's format string: "jpeg", "png", "bgr8; jpeg compressed bgr8",
    "16UC1; compressedDepth png", "32FC1; compressedDepth png", ...
    """
    buf = as_bytes(data)
    if "compresseddepth" in fmt.lower().replace(" ", ""):
        return decode_compressed_depth(fmt, buf)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise UnsupportedEncoding(f"compressed image format {fmt!r}: data does not decode as an image")
    if img.dtype != np.uint8:
        raise UnsupportedEncoding(f"compressed image format {fmt!r}: {img.dtype} colour images are not supported")
    if img.ndim == 2:
        return np.repeat(img[..., None], 3, axis=2)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    # OpenCV decodes to BGR; "rgb8; jpeg compressed bgr8" says the encoder was given BGR too
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decode_compressed_depth(fmt: str, buf: np.ndarray) -> np.ndarray:
    """compressedDepth: a 12-byte header (int32 format, float32 quantA, quantB) then a 16-bit PNG.

    16UC1: the PNG holds millimetres. 32FC1: it holds quantised inverse depth q, and
    depth = quantA / (q - quantB), q = 0 invalid.
    """
    orig = fmt.split(";")[0].strip().lower()
    if "rvl" in fmt.lower():
        raise UnsupportedEncoding(f"compressedDepth format {fmt!r}: RVL is not supported (only png)")
    if buf.size <= COMPRESSED_DEPTH_HEADER:
        raise SourceError(f"compressedDepth message of {buf.size} bytes has no image after its header")
    quant_a, quant_b = np.frombuffer(buf[4:COMPRESSED_DEPTH_HEADER].tobytes(), "<f4")
    q = cv2.imdecode(buf[COMPRESSED_DEPTH_HEADER:], cv2.IMREAD_UNCHANGED)
    if q is None or q.dtype != np.uint16 or q.ndim != 2:
        raise UnsupportedEncoding(f"compressedDepth format {fmt!r}: payload is not a 16-bit single-channel PNG")
    if orig == "16uc1":
        return q.astype(np.float32) / np.float32(1000.0)
    if orig == "32fc1":
        qf = q.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.float32(quant_a) / (qf - np.float32(quant_b))
        return np.where((q > 0) & np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
    raise UnsupportedEncoding(
        f"compressedDepth format {fmt!r}: original encoding {orig!r} not supported (16UC1, 32FC1)"
    )
