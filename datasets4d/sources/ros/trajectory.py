"""Trajectories of logs without images: the poses of a pose topic, or of a tf chain parent <- child."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datasets4d.errors import SourceError
from datasets4d.sources.ros.bag import RosbagLog
from datasets4d.sources.ros.log import MessageLog, read_messages
from datasets4d.sources.ros.mcap import McapLog
from datasets4d.sources.ros.scan import scan_log
from datasets4d.sources.ros.tf import TfTree
from datasets4d.util.geometry import matrix_to_quat


@dataclass
class Trajectory:
    """A timed sequence of rigid poses parent <- child (e.g. map <- base_link)."""

    times_ns: np.ndarray  # (N,) int64
    poses: np.ndarray  # (N, 4, 4)
    parent: str
    child: str
    topic: str = ""

    def to_tum(self) -> np.ndarray:
        """(N, 8): t [s], tx, ty, tz, qx, qy, qz, qw (the TUM trajectory format)."""
        q = np.stack([matrix_to_quat(T[:3, :3]) for T in self.poses]) if len(self.poses) else np.zeros((0, 4))
        return np.column_stack([self.times_ns / 1e9, self.poses[:, :3, 3], q])


def trajectory_of_topic(log: MessageLog, topic: str) -> Trajectory:
    """The poses of a PoseStamped / PoseWithCovarianceStamped / Odometry topic, in message order."""
    types = log.topics()
    if topic not in types:
        raise SourceError(f"{log.path}: no topic {topic}; topics: {', '.join(sorted(types))}")
    if log.role(types[topic]) != "pose":
        raise SourceError(f"{log.path}: topic {topic} is {types[topic]}, not a pose type")
    recs = [rec for _, _, _, rec in read_messages(log, {topic})]
    if not recs:
        raise SourceError(f"{log.path}: topic {topic} has no messages")
    return Trajectory(
        np.asarray([r.stamp_ns for r in recs], np.int64),
        np.stack([r.T for r in recs]),
        recs[0].parent,
        recs[0].child or topic.strip("/"),
        topic,
    )


def read_tf(log: MessageLog) -> TfTree:
    """The whole tf tree of a log (tf and tf_static topics)."""
    return scan_log(log, selected=set()).tf


def trajectory_of_tf(log: MessageLog, parent: str, child: str) -> Trajectory:
    """Parent <- child through the tf tree, at the times of the dynamic samples along the chain."""
    tree = read_tf(log)
    for f in (parent, child):
        if f not in tree.frames:
            raise SourceError(f"{log.path}: frame {f!r} not in tf; frames: {', '.join(sorted(tree.frames))}")
    if not tree.connected(parent, child):
        raise SourceError(f"{log.path}: no tf chain between {parent!r} and {child!r}")
    times = tree.sample_times(parent, child)
    keep, poses = [], []
    for t in times:
        T = tree.lookup(parent, child, t)
        if T is not None:
            keep.append(t)
            poses.append(T)
    return Trajectory(
        np.asarray(keep, np.int64), np.stack(poses) if poses else np.zeros((0, 4, 4)), parent, child, "tf"
    )


def trajectory_from_log(log: MessageLog, topic: str | None, parent: str | None, child: str | None) -> Trajectory:
    """The trajectory of a pose topic, or of the tf chain parent <- child; closes the log."""
    try:
        if topic:
            return trajectory_of_topic(log, topic)
        if parent and child:
            return trajectory_of_tf(log, parent, child)
        raise SourceError("read_trajectory needs a topic, or a parent and a child frame")
    finally:
        log.close()


def read_trajectory(
    path: str, topic: str | None = None, parent: str | None = None, child: str | None = None
) -> Trajectory:
    """A bag's trajectory (ROS 1 .bag, ROS 2 bag folder, read by rosbags): of a pose topic, or of the tf chain."""
    return trajectory_from_log(RosbagLog(path), topic, parent, child)


def read_mcap_trajectory(
    path: str, topic: str | None = None, parent: str | None = None, child: str | None = None
) -> Trajectory:
    """An MCAP file's trajectory (read by mcap): of a pose topic, or of the tf chain parent <- child."""
    return trajectory_from_log(McapLog(path), topic, parent, child)
