"""Raw frames on zenoh keys: a 28-byte little-endian header (magic b"D4DF") then the pixels or a state vector.

The layout is in FORMAT.md, "Live recording (zenoh)".
"""

from __future__ import annotations

import struct

import numpy as np

from datasets4d.errors import SourceError
from datasets4d.sources.ros.images import decode_raw_image

#: Raw frame header, little-endian: magic, version, kind, reserved, stamp (ns, UNIX epoch), height, width, channels.
RAW_HEADER = struct.Struct("<4sBBHqIII")
RAW_MAGIC = b"D4DF"
RAW_VERSION = 1
RAW_KINDS = {1: "rgb8", 2: "16UC1", 3: "32FC1", 4: "state"}
RAW_KIND_IDS = {v: k for k, v in RAW_KINDS.items()}


def encode_raw(kind: str, array: np.ndarray, stamp: int) -> bytes:
    """A raw frame: RAW_HEADER then the little-endian pixels or the float32 state vector.

    rgb8 is HxWx3 uint8, 16UC1 uint16 mm, 32FC1 float32 m; depth `array`s are given in metres.
    """
    a = np.asarray(array)
    if kind == "rgb8":
        a = a.astype(np.uint8)
    elif kind == "16UC1":  # given in metres like every depth here; sent as millimetres
        a = np.clip(np.rint(a * 1000.0), 0, 65535).astype("<u2")
    elif kind in ("32FC1", "state"):
        a = a.astype("<f4")
    else:
        raise ValueError(f"raw kind {kind!r} not one of {list(RAW_KIND_IDS)}")
    if kind == "state":
        h, w, c = 1, a.size, 1
    else:
        h, w = a.shape[:2]
        c = a.shape[2] if a.ndim == 3 else 1
    return (
        RAW_HEADER.pack(RAW_MAGIC, RAW_VERSION, RAW_KIND_IDS[kind], 0, int(stamp), h, w, c)
        + np.ascontiguousarray(a).tobytes()
    )


def decode_raw(payload: bytes) -> tuple[str, int, np.ndarray]:
    """(kind, stamp ns, array) of a raw frame; depth in metres, state float32."""
    if len(payload) < RAW_HEADER.size:
        raise SourceError(f"raw frame of {len(payload)} bytes is shorter than its {RAW_HEADER.size}-byte header")
    magic, version, kind_id, _, stamp, h, w, c = RAW_HEADER.unpack_from(payload)
    if magic != RAW_MAGIC or version != RAW_VERSION or kind_id not in RAW_KINDS:
        raise SourceError(f"raw frame header not understood (magic {magic!r}, version {version}, kind {kind_id})")
    kind = RAW_KINDS[kind_id]
    body = payload[RAW_HEADER.size :]
    if kind == "state":
        return kind, stamp, np.frombuffer(body, "<f4", count=w).astype(np.float32)
    if kind == "rgb8" and c != 3:
        raise SourceError(f"raw rgb8 frame with {c} channels")
    bpp = {"rgb8": 3, "16UC1": 2, "32FC1": 4}[kind]
    return kind, stamp, decode_raw_image(kind, h, w, w * bpp, body)
