"""ROS message types by role, and the header fields every message carries (stamp, frame_id).

Messages are read by attribute (rosbags dataclasses, mcap-ros2 decoded objects), so ROS 1 and
ROS 2 layouts both work.
"""

from __future__ import annotations

from typing import Any

#: Message types by role; ROS 1 names ("sensor_msgs/Image") are normalised to ROS 2 first.
ROLES = {
    "sensor_msgs/msg/Image": "image",
    "sensor_msgs/msg/CompressedImage": "image",
    "sensor_msgs/msg/CameraInfo": "camera_info",
    "sensor_msgs/msg/JointState": "joint_state",
    "tf2_msgs/msg/TFMessage": "tf",
    "geometry_msgs/msg/TransformStamped": "tf",
    "geometry_msgs/msg/PoseStamped": "pose",
    "geometry_msgs/msg/PoseWithCovarianceStamped": "pose",
    "nav_msgs/msg/Odometry": "pose",
}


def normalise_msgtype(msgtype: str) -> str:
    """`pkg/Type` (ROS 1) -> `pkg/msg/Type` (ROS 2); ROS 2 names stay as they are."""
    parts = msgtype.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else msgtype


def role_of(msgtype: str) -> str:
    """What a message type is used for here: image, camera_info, joint_state, tf, pose or other."""
    return ROLES.get(normalise_msgtype(msgtype), "other")


def clean_frame(frame_id: str) -> str:
    """Tf frame ids without the leading slash ROS 1 often writes."""
    return frame_id.lstrip("/")


def stamp_ns(stamp: Any) -> int:
    """builtin_interfaces/Time (sec, nanosec) or ROS 1 time (secs, nsecs) in nanoseconds."""
    sec = getattr(stamp, "sec", None)
    if sec is None:
        return int(stamp.secs) * 1_000_000_000 + int(stamp.nsecs)
    return int(sec) * 1_000_000_000 + int(getattr(stamp, "nanosec", getattr(stamp, "nsec", 0)))
