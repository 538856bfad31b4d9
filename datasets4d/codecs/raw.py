"""Generic array frame codec: a tiny header plus raw little-endian data, optionally zlib-compressed."""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from datasets4d.codecs.base import CodecError, FrameCodec, as_array, as_buffer, shape_str

# Stored dtype codes: the position in this tuple. Append only, never reorder.
DTYPES = ("bool", "uint8", "uint16", "int16", "int32", "int64", "float16", "float32", "float64")
MAGIC = b"D4R"
VERSION = 1
FLAG_ZLIB = 1
_HEAD = struct.Struct("<3sBBBB")  # magic, version, dtype code, flags, ndim; then ndim x uint32 shape


@dataclass(frozen=True)
class RawCodec(FrameCodec):
    """Any array of one dtype (optionally one fixed shape), stored as raw little-endian bytes.

    Layout: ``b"D4R"``, version (1), dtype code (index into ``DTYPES``), flags
    (bit 0 = zlib level 1), ndim, ndim x uint32 shape, then the data.
    Floating targets accept any float input and cast it (float16 rounds to
    nearest; beyond +-65504 becomes inf); int and bool targets need that exact dtype.

    Error bound: exact (``max_error = 0``) except for ``float16``, whose bound is
    relative: 2^-11 of the value for normal numbers (``max_error = None``).
    """

    dtype: str = "float32"
    shape: tuple[int, ...] | None = None
    compress: bool = False
    name: ClassVar[str] = "raw"

    def __post_init__(self) -> None:
        if self.dtype not in DTYPES:
            raise ValueError(f"{self.name}: dtype must be one of {', '.join(DTYPES)}, got {self.dtype!r}")
        if self.shape is not None:
            shape = tuple(self.shape)
            if not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
                raise ValueError(f"{self.name}: shape must be a list of non-negative ints, got {self.shape!r}")
            object.__setattr__(self, "shape", shape)
        if not isinstance(self.compress, bool):
            raise ValueError(f"{self.name}: compress must be a bool, got {self.compress!r}")

    @property
    def max_error(self) -> float | None:  # type: ignore[override]
        """0.0 (exact), or None for float16 (relative 2^-11 rounding)."""
        return None if self.dtype == "float16" else 0.0

    def encode(self, arr: Any) -> bytes:
        """Array -> header + raw bytes (zlib level 1 when ``compress``)."""
        a = as_array(self.name, arr)
        target = np.dtype(self.dtype)
        if a.dtype != target and not (target.kind == "f" and a.dtype.kind == "f"):
            raise CodecError(f"{self.name}: expected {self.dtype} (or any float for a float codec), got {shape_str(a)}")
        if self.shape is not None and a.shape != self.shape:
            raise CodecError(f"{self.name}: expected shape {self.shape}, got {shape_str(a)}")
        if a.ndim > 255 or any(n >= 2**32 for n in a.shape):
            raise CodecError(f"{self.name}: shape {a.shape} too large")
        payload = np.ascontiguousarray(a, dtype=target.newbyteorder("<")).tobytes()
        flags = 0
        if self.compress:
            payload, flags = zlib.compress(payload, 1), FLAG_ZLIB
        head = _HEAD.pack(MAGIC, VERSION, DTYPES.index(self.dtype), flags, a.ndim)
        return head + struct.pack(f"<{a.ndim}I", *a.shape) + payload

    def decode(self, data: Any) -> np.ndarray:
        """Header + raw bytes -> a writable array of the codec's dtype."""
        buf = as_buffer(self.name, data)
        if buf.size < _HEAD.size:
            raise CodecError(f"{self.name}: truncated header ({buf.size} bytes)")
        magic, version, code, flags, ndim = _HEAD.unpack_from(buf)
        if magic != MAGIC or version != VERSION or code >= len(DTYPES) or flags & ~FLAG_ZLIB:
            raise CodecError(
                f"{self.name}: bad header (magic {magic!r}, version {version}, dtype {code}, flags {flags})"
            )
        if DTYPES[code] != self.dtype:
            raise CodecError(f"{self.name}: stored dtype {DTYPES[code]}, codec dtype {self.dtype}")
        start = _HEAD.size + 4 * ndim
        if buf.size < start:
            raise CodecError(f"{self.name}: truncated header ({buf.size} bytes)")
        shape = struct.unpack_from(f"<{ndim}I", buf, _HEAD.size)
        if self.shape is not None and shape != self.shape:
            raise CodecError(f"{self.name}: stored shape {shape}, codec shape {self.shape}")
        dtype = np.dtype(self.dtype).newbyteorder("<")
        size = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        payload = buf[start:]
        if flags & FLAG_ZLIB:
            payload = self._inflate(payload, size)
        if payload.size != size:
            raise CodecError(f"{self.name}: {payload.size} data bytes, shape {shape} needs {size}")
        out = payload.view(dtype).reshape(shape)
        return out.astype(np.dtype(self.dtype), copy=True)

    def _inflate(self, payload: np.ndarray, size: int) -> np.ndarray:
        """zlib-decompress at most ``size + 1`` bytes (so corrupt input cannot blow up memory)."""
        inflater = zlib.decompressobj()
        try:
            out = inflater.decompress(payload, size + 1)
        except zlib.error as exc:
            raise CodecError(f"{self.name}: corrupt zlib data: {exc}") from None
        if not inflater.eof or inflater.unused_data:
            raise CodecError(f"{self.name}: corrupt or truncated zlib data")
        return np.frombuffer(out, dtype=np.uint8)
