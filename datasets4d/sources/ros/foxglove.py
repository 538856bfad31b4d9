"""Foxglove schemas (RawImage, CompressedImage, CameraCalibration, FrameTransform(s), PoseInFrame) -> records.

Messages are JSON dicts (bytes fields base64-encoded) or protobuf objects; both are read by key.
"""

from __future__ import annotations

import base64
from typing import Any

import numpy as np

from datasets4d.errors import SourceError
from datasets4d.sources.ros.images import (
    decode_compressed_image,
    decode_raw_image,
    is_depth_encoding,
    is_supported_pixel_encoding,
    unsupported_pixel_encoding,
)
from datasets4d.sources.ros.msgtypes import clean_frame
from datasets4d.sources.ros.records import CameraInfoRecord, ImageRecord, TransformRecord, transform_matrix

FOXGLOVE_ROLES = {
    "foxglove.RawImage": "image",
    "foxglove.CompressedImage": "image",
    "foxglove.CameraCalibration": "camera_info",
    "foxglove.FrameTransform": "tf",
    "foxglove.FrameTransforms": "tf",
    "foxglove.PoseInFrame": "pose",
}


def _get(msg: Any, key: str, default: Any = None) -> Any:
    if isinstance(msg, dict):
        return msg.get(key, default)
    return getattr(msg, key, default)


def _stamp(msg: Any) -> int:
    ts = _get(msg, "timestamp")
    if ts is None:
        return 0
    if hasattr(ts, "ToNanoseconds"):  # google.protobuf.Timestamp
        return int(ts.ToNanoseconds())
    return int(_get(ts, "sec", 0)) * 1_000_000_000 + int(_get(ts, "nsec", _get(ts, "nanosec", 0)))


def _frame(msg: Any, key: str = "frame_id") -> str:
    return clean_frame(str(_get(msg, key, "")))


def _bytes(data: Any) -> bytes:
    if isinstance(data, str):  # JSON encodes bytes fields as base64
        return base64.b64decode(data)
    return bytes(data)


def _vec(v: Any, keys: str) -> list[float]:
    return [float(_get(v, k, 0.0)) for k in keys]


def _rigid(translation: Any, rotation: Any) -> np.ndarray:
    return transform_matrix(
        _vec(translation, "xyz") if translation is not None else [0.0, 0.0, 0.0],
        _vec(rotation, "xyzw") if rotation is not None else [0.0, 0.0, 0.0, 1.0],
    )


def _raw_image(msg: Any) -> ImageRecord:
    enc, h, w, step = (
        str(_get(msg, "encoding")),
        int(_get(msg, "height")),
        int(_get(msg, "width")),
        int(_get(msg, "step", 0)),
    )
    data = _bytes(_get(msg, "data", b""))
    if not is_supported_pixel_encoding(enc):
        raise unsupported_pixel_encoding(enc)
    return ImageRecord(
        _stamp(msg), _frame(msg), is_depth_encoding(enc), enc, lambda: decode_raw_image(enc, h, w, step, data)
    )


def _compressed_image(msg: Any) -> ImageRecord:
    fmt = str(_get(msg, "format", ""))
    data = _bytes(_get(msg, "data", b""))
    return ImageRecord(
        _stamp(msg), _frame(msg), is_depth_encoding(fmt), fmt, lambda: decode_compressed_image(fmt, data)
    )


def _calibration(msg: Any) -> CameraInfoRecord:
    return CameraInfoRecord(
        _stamp(msg),
        _frame(msg),
        np.asarray(list(_get(msg, "K")), np.float64).reshape(3, 3),
        int(_get(msg, "width", 0)),
        int(_get(msg, "height", 0)),
        str(_get(msg, "distortion_model", "")),
        [float(x) for x in _get(msg, "D", [])],
    )


def _transform(msg: Any) -> TransformRecord:
    return TransformRecord(
        _stamp(msg),
        _frame(msg, "parent_frame_id"),
        _frame(msg, "child_frame_id"),
        _rigid(_get(msg, "translation"), _get(msg, "rotation")),
    )


def _pose_in_frame(msg: Any) -> TransformRecord:
    pose = _get(msg, "pose")
    return TransformRecord(_stamp(msg), _frame(msg), "", _rigid(_get(pose, "position"), _get(pose, "orientation")))


_RECORDS = {
    "foxglove.RawImage": _raw_image,
    "foxglove.CompressedImage": _compressed_image,
    "foxglove.CameraCalibration": _calibration,
    "foxglove.FrameTransform": lambda msg: [_transform(msg)],
    "foxglove.FrameTransforms": lambda msg: [_transform(t) for t in _get(msg, "transforms", [])],
    "foxglove.PoseInFrame": _pose_in_frame,
}


def foxglove_record(schema: str, msg: Any) -> Any:
    """Records of a Foxglove-schema message (the same records ROS messages give)."""
    if schema not in _RECORDS:
        raise SourceError(f"schema {schema} is not supported")
    return _RECORDS[schema](msg)
