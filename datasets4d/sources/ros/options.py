"""The options the rosbag and mcap sources read, and the parsers of their values."""

from __future__ import annotations

from typing import Any

import numpy as np

from datasets4d.errors import SourceError
from datasets4d.sources.base import Option, parse_bool

#: What RosbagSource and McapSource read from their options (the flag=True ones are `d4d ingest` flags).
OPTIONS = (
    Option("tolerance", float, "timestamp matching tolerance in seconds (sync)", "S", flag=True),
    Option("topics", str, "topics to use (default: auto-detected by type)", "T1,T2", flag=True),
    Option("fixed_frame", str, "tf frame camera poses are expressed in (default: the tf root)", "FRAME", flag=True),
    Option("intrinsics", str, "camera intrinsics (when the log has no CameraInfo)", "FX,FY,CX,CY", flag=True),
    Option("sync_tolerance", float, "timestamp matching tolerance in seconds (takes precedence over tolerance)", "S"),
    Option("state_topic", str, "JointState topic of the robot state (default: the one named joint_states)", "TOPIC"),
    Option("pose_topic", str, "PoseStamped/Odometry topic added to the tf tree", "TOPIC"),
    Option("pose_frame", str, "frame a PoseStamped is the pose of (default: the reference camera's)", "FRAME"),
    Option("report", parse_bool, "print the sync report of each log (default true)", "BOOL"),
    Option("embodiment", str, "embodiment of the episodes (default robot)", "NAME"),
    Option("robot_type", str, "robot type of the episodes", "NAME"),
    Option("task", str, "task of the episodes", "TEXT"),
)


def parse_topics(value: Any) -> list[str] | None:
    """The `topics` option: a list, or a comma-separated string; None = auto-detect."""
    if value in (None, "", []):
        return None
    items = value.split(",") if isinstance(value, str) else list(value)
    return [t.strip() for t in items if t.strip()]


def parse_intrinsics(value: Any) -> np.ndarray | None:
    """The `intrinsics` option: "fx,fy,cx,cy", four numbers, or a 3x3 matrix."""
    if value is None or isinstance(value, str) and not value.strip():
        return None
    try:
        v = np.asarray([float(x) for x in value.split(",")] if isinstance(value, str) else value, np.float64)
    except ValueError:
        raise SourceError(f"intrinsics {value!r}: expected fx,fy,cx,cy") from None
    if v.shape == (3, 3):
        return v
    if v.size != 4:
        raise SourceError(f"intrinsics {value!r}: expected fx,fy,cx,cy")
    fx, fy, cx, cy = v
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
