"""Pass 1 over a log: every message of the selected topics except image pixels.

Timestamps, CameraInfo, JointState, tf and poses are kept; of each image topic only the stamps,
the encoding and the size of its first image (decoded, so an unsupported encoding fails before any
frame is written).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from datasets4d.sources.ros.log import MessageLog, decode_image, read_messages
from datasets4d.sources.ros.records import CameraInfoRecord, ImageRecord, JointStateRecord, TransformRecord
from datasets4d.sources.ros.tf import TfTree


@dataclass
class ImageTopic:
    """An image topic: its frame, colour or depth, encoding, stamps and image size."""

    topic: str
    frame_id: str
    is_depth: bool
    encoding: str
    stamps: list[int] = field(default_factory=list)  # header stamp (log time when unset), message order
    size: tuple[int, int] | None = None  # (width, height) of the first image


@dataclass
class LogContents:
    """Everything of a log except image pixels."""

    types: dict[str, str]
    images: dict[str, ImageTopic] = field(default_factory=dict)
    camera_infos: dict[str, list[CameraInfoRecord]] = field(default_factory=dict)
    joint_states: dict[str, list[JointStateRecord]] = field(default_factory=dict)
    poses: dict[str, list[TransformRecord]] = field(default_factory=dict)
    tf: TfTree = field(default_factory=TfTree)
    tf_topics: list[str] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)


def scan_log(log: MessageLog, selected: set[str] | None = None) -> LogContents:
    """Pass 1: read every message of the selected topics (all by default; tf always), keeping no pixels."""
    types = log.topics()
    use = {
        t
        for t, ty in types.items()
        if log.role(ty) != "other" and (selected is None or t in selected or log.role(ty) == "tf")
    }
    out = LogContents(types=types)
    for topic, i, log_ns, rec in read_messages(log, use):
        out.counts[topic] = out.counts.get(topic, 0) + 1
        role = log.role(types[topic])
        if role == "image":
            _add_image(log, out, topic, i, log_ns, rec)
        elif role == "camera_info":
            out.camera_infos.setdefault(topic, []).append(rec)
        elif role == "joint_state":
            if rec.stamp_ns == 0:
                rec.stamp_ns = log_ns
            out.joint_states.setdefault(topic, []).append(rec)
        elif role == "tf":
            if topic not in out.tf_topics:
                out.tf_topics.append(topic)
            for tr in rec:
                out.tf.add(tr, static="static" in topic, source=topic)
        elif role == "pose":
            if rec.stamp_ns == 0:
                rec.stamp_ns = log_ns
            out.poses.setdefault(topic, []).append(rec)
    return out


def _add_image(log: MessageLog, out: LogContents, topic: str, i: int, log_ns: int, rec: ImageRecord) -> None:
    img = out.images.get(topic)
    if img is None:
        img = out.images[topic] = ImageTopic(topic, rec.frame_id, rec.is_depth, rec.encoding)
        arr = decode_image(log, topic, i, log_ns, rec)  # unsupported encodings fail here, before any frame
        img.size = (arr.shape[1], arr.shape[0])
    img.stamps.append(rec.stamp_ns or log_ns)
