"""Records: what the sources keep of each message, and how ROS messages become them.

There are image, calibration, joint state and transform records.

ROS 1 and ROS 2 layouts both work (ROS 1 CameraInfo spells ``K``, ROS 2 ``k``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from datasets4d.errors import SourceError
from datasets4d.sources.ros.images import (
    decode_compressed_image,
    decode_raw_image,
    is_depth_encoding,
    is_supported_pixel_encoding,
    unsupported_pixel_encoding,
)
from datasets4d.sources.ros.msgtypes import clean_frame, role_of, stamp_ns
from datasets4d.util.geometry import pose_from_quat


@dataclass
class ImageRecord:
    """An image message: when, which frame, whether colour or depth, and how to decode it."""

    stamp_ns: int
    frame_id: str
    is_depth: bool
    encoding: str
    decode: Callable[[], np.ndarray]  # -> HxWx3 uint8 RGB, or HxW float32 metres (0 = invalid)


@dataclass
class CameraInfoRecord:
    """A camera calibration: K, image size and distortion."""

    stamp_ns: int
    frame_id: str
    K: np.ndarray  # 3x3 float64
    width: int
    height: int
    distortion_model: str = ""
    D: list[float] = field(default_factory=list)


@dataclass
class JointStateRecord:
    """Joint names and positions at one time."""

    stamp_ns: int
    names: list[str]
    position: np.ndarray  # float32


@dataclass
class TransformRecord:
    """parent <- child rigid transform (the child's pose in the parent frame)."""

    stamp_ns: int
    parent: str
    child: str
    T: np.ndarray  # 4x4 float64


def transform_matrix(translation: Sequence[float], quat_xyzw: Sequence[float]) -> np.ndarray:
    """4x4 from a translation and a quaternion (x, y, z, w); SourceError for a zero quaternion."""
    try:
        return pose_from_quat(translation, quat_xyzw)
    except ValueError:
        raise SourceError("zero quaternion in a transform") from None


# ----- ROS messages -> records -------------------------------------------------------------


def image_record(msg: Any, compressed: bool) -> ImageRecord:
    """ImageRecord of a sensor_msgs/Image or CompressedImage (decoding deferred)."""
    t = stamp_ns(msg.header.stamp)
    frame = clean_frame(msg.header.frame_id)
    if compressed:
        fmt = str(msg.format)
        return ImageRecord(t, frame, is_depth_encoding(fmt), fmt, lambda: decode_compressed_image(fmt, msg.data))
    enc = str(msg.encoding)
    if not is_supported_pixel_encoding(enc):
        raise unsupported_pixel_encoding(enc)
    return ImageRecord(
        t,
        frame,
        is_depth_encoding(enc),
        enc,
        lambda: decode_raw_image(enc, int(msg.height), int(msg.width), int(msg.step), msg.data, bool(msg.is_bigendian)),
    )


def camera_info_record(msg: Any) -> CameraInfoRecord:
    """sensor_msgs/CameraInfo -> K (3x3), size, distortion (ROS 1 `K`/`D` or ROS 2 `k`/`d`)."""
    k = getattr(msg, "k", None)
    if k is None:
        k = msg.K
    d = getattr(msg, "d", None)
    if d is None:
        d = getattr(msg, "D", [])
    K = np.asarray(k, np.float64).reshape(3, 3)
    return CameraInfoRecord(
        stamp_ns(msg.header.stamp),
        clean_frame(msg.header.frame_id),
        K,
        int(msg.width),
        int(msg.height),
        str(getattr(msg, "distortion_model", "")),
        [float(x) for x in np.asarray(d).ravel()],
    )


def joint_state_record(msg: Any) -> JointStateRecord:
    """sensor_msgs/JointState -> names and positions (float32)."""
    return JointStateRecord(
        stamp_ns(msg.header.stamp), [str(n) for n in msg.name], np.asarray(msg.position, np.float32).ravel()
    )


def rigid_matrix(translation: Any, rotation: Any) -> np.ndarray:
    """4x4 from geometry_msgs Vector3/Point and Quaternion (attribute access)."""
    return transform_matrix(
        [float(translation.x), float(translation.y), float(translation.z)],
        [float(rotation.x), float(rotation.y), float(rotation.z), float(rotation.w)],
    )


def tf_records(msg: Any) -> list[TransformRecord]:
    """tf2_msgs/TFMessage or a single TransformStamped -> parent <- child transforms."""
    items = msg.transforms if hasattr(msg, "transforms") else [msg]
    return [
        TransformRecord(
            stamp_ns(t.header.stamp),
            clean_frame(t.header.frame_id),
            clean_frame(t.child_frame_id),
            rigid_matrix(t.transform.translation, t.transform.rotation),
        )
        for t in items
    ]


def pose_record(msg: Any, child_frame: str) -> TransformRecord:
    """PoseStamped / PoseWithCovarianceStamped / Odometry -> header.frame_id <- child transform.

    Odometry names its child (`child_frame_id`); a PoseStamped does not, so the caller
    says which frame it is the pose of (`child_frame`).
    """
    pose = msg.pose
    pose = getattr(pose, "pose", pose)  # PoseWithCovariance(Stamped) / Odometry nest one level more
    child = clean_frame(getattr(msg, "child_frame_id", "") or child_frame)
    return TransformRecord(
        stamp_ns(msg.header.stamp),
        clean_frame(msg.header.frame_id),
        child,
        rigid_matrix(pose.position, pose.orientation),
    )


def ros_record(msgtype: str, msg: Any) -> Any:
    """The record(s) of one decoded ROS message, by the role of its type (the message itself for others)."""
    role = role_of(msgtype)
    if role == "image":
        return image_record(msg, compressed=msgtype.endswith("CompressedImage"))
    if role == "camera_info":
        return camera_info_record(msg)
    if role == "joint_state":
        return joint_state_record(msg)
    if role == "tf":
        return tf_records(msg)
    if role == "pose":
        return pose_record(msg, child_frame="")
    return msg
