"""ROS 1 `.bag` and ROS 2 bags (sqlite3 or mcap storage) through rosbags' AnyReader: one episode per bag.

Reading is two passes over the bag. The first reads every message except image pixels
(timestamps, CameraInfo, JointState, tf, poses), picks the topics and plans the
synchronisation; the second decodes images and yields frames in the plan's order, so
memory stays bounded by the time skew between topics.

Topics are auto-detected by message type or chosen with `topics`. Cameras are the colour
image topics, sorted by name; the first is the sync reference. A depth topic belongs to the
camera with the same `frame_id`; CameraInfo is found in the camera's namespace (or by
`frame_id`). Camera poses are world <- camera through the tf tree (tf, tf_static and the
selected PoseStamped/Odometry topics) from the image's `frame_id` (an optical frame, i.e.
OpenCV axes) to the fixed frame (`fixed_frame`, default the root of that frame's tree).

Options: topics (list or comma string), sync_tolerance or tolerance (s; default half the
reference period), fixed_frame, intrinsics ("fx,fy,cx,cy" for cameras without CameraInfo),
state_topic, pose_topic, pose_frame (the frame a PoseStamped is the pose of; default the
reference camera's frame).
"""

from __future__ import annotations

import hashlib
import os
import sys
from collections import defaultdict
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from datasets4d.errors import SourceError
from datasets4d.format.records import EpisodeData, FrameData
from datasets4d.sources.base import Source, in_background
from datasets4d.sources.ros.messages import (
    CameraInfoRecord,
    ImageRecord,
    JointStateRecord,
    TfTree,
    TransformRecord,
    camera_info_record,
    default_tolerance,
    format_sync_report,
    image_record,
    joint_state_record,
    matrix_to_quat,
    nearest_indices,
    normalise_msgtype,
    pose_record,
    role_of,
    synchronise,
    tf_records,
)

CONVERTER = "rosbag 1.0"


# ----- message logs: what the episode assembly needs from a reader ------------------------


class MessageLog:
    """A recorded message log (bag, MCAP file): topics, and decoded messages in log order.

    Subclasses implement `topics`, `_iter_raw` and `close`; `record` turns a decoded message
    into the records of ros_messages (overridden for non-ROS schemas such as Foxglove's).
    """

    path: str
    storage: str = ""
    start_ns: int = 0  # log time of the first message (offsets in messages are relative to it)

    def topics(self) -> dict[str, str]:
        """Topic -> message type (ROS 2 spelling)."""
        raise NotImplementedError

    def message_counts(self) -> dict[str, int]:
        return {}

    def role(self, msgtype: str) -> str:
        return role_of(msgtype)

    def record(self, topic: str, msgtype: str, msg: Any) -> Any:
        """The ros_messages record(s) of one decoded message, by role."""
        role = self.role(msgtype)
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

    def messages(self, topics: set[str]) -> Iterator[tuple[str, int, int, Any]]:
        """(topic, index within topic, log time ns, record) in log order; errors name file, topic, offset."""
        counts: dict[str, int] = defaultdict(int)
        types = self.topics()
        last = "the start"
        it = self._iter_raw(topics)
        while True:
            try:
                topic, log_ns, decoded = next(it)
            except StopIteration:
                return
            except SourceError:
                raise
            except Exception as e:  # corrupt chunk, truncated file, CRC mismatch, ...
                raise SourceError(
                    f"{self.path}: damaged data after {last}{self.damage_hint()}: {type(e).__name__}: {e}"
                ) from None
            i = counts[topic]
            counts[topic] += 1
            where = f"topic {topic} message {i} (log time +{self.offset_s(log_ns):.3f} s)"
            try:
                rec = self.record(topic, types[topic], decoded() if callable(decoded) else decoded)
            except SourceError as e:
                raise type(e)(f"{self.path}: {where}: {e}") from None
            except Exception as e:
                raise SourceError(
                    f"{self.path}: {where}: cannot decode {types[topic]}: {type(e).__name__}: {e}"
                ) from None
            last = where
            yield topic, i, log_ns, rec

    def offset_s(self, log_ns: int) -> float:
        return (log_ns - self.start_ns) / 1e9

    def damage_hint(self) -> str:
        """Where the damage is, when the format can tell (e.g. a ROS 1 chunk's byte offset)."""
        return ""

    def _iter_raw(self, topics: set[str]) -> Iterator[tuple[str, int, Any]]:
        raise NotImplementedError

    def close(self) -> None:
        pass


class RosbagLog(MessageLog):
    """A ROS 1 bag or ROS 2 bag folder (sqlite3 / mcap) read with rosbags' AnyReader."""

    def __init__(self, path: str) -> None:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self.path = path
        try:
            self.reader = AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            self.reader.open()
        except Exception as e:
            raise SourceError(
                f"{path}: cannot open bag: {type(e).__name__}: {(str(e).strip().splitlines() or [''])[0]}"
            ) from None
        self.is_ros1 = self.reader.is_ros1 if hasattr(self.reader, "is_ros1") else str(path).endswith(".bag")
        self.storage = "ros1" if self.is_ros1 else "ros2-" + _ros2_storage(path)
        self.start_ns = self.reader.start_time if self.reader.message_count else 0
        self._types = {c.topic: normalise_msgtype(c.msgtype) for c in self.reader.connections}

    def topics(self) -> dict[str, str]:
        return dict(self._types)

    def message_counts(self) -> dict[str, int]:
        out: dict[str, int] = defaultdict(int)
        for c in self.reader.connections:
            out[c.topic] += c.msgcount
        return dict(out)

    def _iter_raw(self, topics: set[str]) -> Iterator[tuple[str, int, Any]]:
        conns = [c for c in self.reader.connections if c.topic in topics]
        if not conns:
            return
        for conn, t, raw in self.reader.messages(connections=conns):
            yield conn.topic, t, (lambda raw=raw, conn=conn: self.reader.deserialize(raw, conn.msgtype))

    def damage_hint(self) -> str:
        # ROS 1 chunks are compressed (lz4/bz2) one by one: the first that fails names the spot
        for r in getattr(self.reader, "readers", []):
            chunks = getattr(r, "chunks", None)
            if not chunks or getattr(r, "bio", None) is None:
                continue
            names = {c.id: c.topic for c in r.connections}
            infos = {ci.pos: ci for ci in getattr(r, "chunk_infos", [])}
            for pos in sorted(chunks):
                ch = chunks[pos]
                try:
                    r.bio.seek(ch.datapos)
                    ch.decompressor(r.bio.read(ch.datasize))
                except Exception:
                    topics = sorted({names.get(cid, "?") for cid in getattr(infos.get(pos), "connection_counts", {})})
                    return f", in the chunk at byte {pos} (topics {', '.join(topics) or '?'})"
        return ""

    def close(self) -> None:
        try:
            self.reader.close()
        except Exception:
            pass


def _ros2_storage(path: str) -> str:
    p = Path(path)
    if p.is_dir():
        return "mcap" if any(f.suffix == ".mcap" for f in p.iterdir()) else "sqlite3"
    return "mcap" if p.suffix == ".mcap" else "sqlite3"


def file_checksum(path: str) -> str:
    """sha256 of a file, or of every file of a bag folder (names and bytes, in name order)."""
    h = hashlib.sha256()
    p = Path(path)
    files = sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else [p]
    for f in files:
        if p.is_dir():
            h.update(str(f.relative_to(p)).encode() + b"\0")
        try:
            with open(f, "rb") as fh:
                for block in iter(lambda: fh.read(1 << 20), b""):
                    h.update(block)
        except OSError as e:
            raise SourceError(f"{f}: cannot read: {e.strerror or e}") from None
    return h.hexdigest()


# ----- pass 1: what the log holds ----------------------------------------------------------


@dataclass
class ImageTopic:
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
    """Pass 1: read every message of the selected topics (all by default), keeping no pixels."""
    types = log.topics()
    use = {
        t
        for t, ty in types.items()
        if log.role(ty) != "other" and (selected is None or t in selected or log.role(ty) == "tf")
    }
    out = LogContents(types=types)
    for topic, i, log_ns, rec in log.messages(use):
        out.counts[topic] = out.counts.get(topic, 0) + 1
        role = log.role(types[topic])
        if role == "image":
            img = out.images.get(topic)
            if img is None:
                img = out.images[topic] = ImageTopic(topic, rec.frame_id, rec.is_depth, rec.encoding)
                arr = _decode(log, topic, i, log_ns, rec)  # unsupported encodings fail here, before any frame
                img.size = (arr.shape[1], arr.shape[0])
            img.stamps.append(rec.stamp_ns or log_ns)
        elif role == "camera_info":
            out.camera_infos.setdefault(topic, []).append(rec)
        elif role == "joint_state":
            if rec.stamp_ns == 0:
                rec.stamp_ns = log_ns
            out.joint_states.setdefault(topic, []).append(rec)
        elif role == "tf":
            static = "static" in topic
            if topic not in out.tf_topics:
                out.tf_topics.append(topic)
            for tr in rec:
                out.tf.add(tr, static=static, source=topic)
        elif role == "pose":
            if rec.stamp_ns == 0:
                rec.stamp_ns = log_ns
            out.poses.setdefault(topic, []).append(rec)
    return out


def _decode(log: MessageLog, topic: str, i: int, log_ns: int, rec: ImageRecord) -> np.ndarray:
    try:
        return rec.decode()
    except SourceError as e:
        raise type(e)(f"{log.path}: topic {topic} message {i} (log time +{log.offset_s(log_ns):.3f} s): {e}") from None
    except Exception as e:
        raise SourceError(
            f"{log.path}: topic {topic} message {i} (log time +{log.offset_s(log_ns):.3f} s): cannot decode image: {type(e).__name__}: {e}"
        ) from None


# ----- planning: cameras, sync, poses ------------------------------------------------------


@dataclass
class Camera:
    name: str
    topic: str
    frame_id: str
    depth_topic: str | None = None
    info_topic: str | None = None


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


#: image_transport sub-topics: "/cam0/image_raw/compressed" is the image "/cam0/image_raw".
TRANSPORTS = ("compressed", "compressedDepth", "theora", "zstd")


def base_topic(topic: str) -> str:
    """The image topic without its image_transport suffix."""
    head, _, last = topic.rstrip("/").rpartition("/")
    return head if last in TRANSPORTS and head else topic


def camera_name(topic: str) -> str:
    """A camera name from its topic: the namespace ("/cam0/image_raw/compressed" -> "cam0", "/camera/color/image_raw" -> "camera_color")."""
    base = base_topic(topic).strip("/")
    ns = os.path.dirname(base)
    return (ns or base).replace("/", "_") or "cam0"


def _namespace(topic: str) -> str:
    """The namespace of an image's base topic (where its CameraInfo lives)."""
    return os.path.dirname(base_topic(topic).rstrip("/"))


def plan_cameras(
    log: MessageLog, c: LogContents, selected: list[str] | None, intrinsics: np.ndarray | None
) -> tuple[list[Camera], list[str]]:
    """Colour cameras with their depth and CameraInfo topics; the list of topics not used."""
    colour = sorted(t for t, img in c.images.items() if not img.is_depth and (selected is None or t in selected))
    if not colour:
        listing = ", ".join(f"{t} ({ty})" for t, ty in sorted(c.types.items())) or "none"
        chosen = f" among the selected topics ({', '.join(selected)})" if selected is not None else ""
        raise SourceError(f"no image topic in {log.path}{chosen}; topics: {listing}")
    depth = [t for t, img in c.images.items() if img.is_depth and (selected is None or t in selected)]
    cams: list[Camera] = []
    names: set[str] = set()
    for t in colour:
        name = camera_name(t)
        while name in names:
            name += "_"
        names.add(name)
        cams.append(Camera(name, t, c.images[t].frame_id))
    used = set(colour)
    for cam in cams:
        same_frame = [d for d in depth if c.images[d].frame_id == cam.frame_id and d not in used]
        same_frame.sort(key=lambda d: (_namespace(d) != _namespace(cam.topic), d))
        if same_frame:
            cam.depth_topic = same_frame[0]
            used.add(cam.depth_topic)
        infos = [i for i in c.camera_infos if selected is None or i in selected]
        by_ns = [i for i in infos if _namespace(i) == _namespace(cam.topic)]
        by_frame = [i for i in infos if c.camera_infos[i][0].frame_id == cam.frame_id]
        if by_ns or by_frame:
            cam.info_topic = sorted(by_ns or by_frame)[0]
            used.add(cam.info_topic)
        elif intrinsics is None:
            raise SourceError(
                f"{log.path}: camera topic {cam.topic} has no CameraInfo (none in {_namespace(cam.topic) or '/'} "
                f"or with frame_id {cam.frame_id!r}); pass --intrinsics fx,fy,cx,cy to use it anyway"
            )
        if cam.info_topic:
            info = c.camera_infos[cam.info_topic][0]
            w, h = c.images[cam.topic].size
            if info.width and info.height and (info.width, info.height) != (w, h):
                raise SourceError(
                    f"{log.path}: CameraInfo {cam.info_topic} is {info.width}x{info.height} but images on {cam.topic} are {w}x{h}"
                )
    return cams, sorted(t for t in c.images if t not in used)


def _pick_state_topic(c: LogContents, selected: list[str] | None, option: str | None) -> str | None:
    if option:
        if option not in c.joint_states:
            raise SourceError(f"state topic {option} has no JointState messages")
        return option
    cands = [t for t in c.joint_states if selected is None or t in selected]
    return sorted(cands, key=lambda t: (not t.endswith("joint_states"), t))[0] if cands else None


def _add_pose_topics(
    c: LogContents, cams: list[Camera], selected: list[str] | None, option: str | None, pose_frame: str | None
) -> list[str]:
    """Pose topics become tf edges: explicitly chosen ones, or one PoseStamped when tf leaves the camera unconnected."""
    if option:
        chosen = [option]
    elif selected is not None:
        chosen = [t for t in c.poses if t in selected]
    else:
        ref = cams[0].frame_id
        chosen = sorted(c.poses)[:1] if ref not in c.tf.parent and len(c.poses) == 1 else []
    for t in chosen:
        if t not in c.poses:
            raise SourceError(f"pose topic {t} has no PoseStamped/Odometry messages")
        for rec in c.poses[t]:
            if not rec.child:
                rec.child = pose_frame or cams[0].frame_id
            c.tf.add(rec, source=t)
    return chosen


@dataclass
class EpisodePlan:
    cameras: list[Camera]
    stamps: dict[str, np.ndarray]  # stream -> stamps (ns) in time order
    order: dict[str, np.ndarray]  # stream -> message index of each sorted stamp
    keep: np.ndarray  # kept reference positions (in sorted order)
    match: dict[str, np.ndarray]
    poses: dict[str, np.ndarray] | None  # camera -> (N, 4, 4)
    intrinsics: dict[str, np.ndarray]  # camera -> (N, 3, 3)
    state: np.ndarray | None  # (N, D)
    report: dict[str, Any]
    meta: dict[str, Any]


def plan_episode(log: MessageLog, c: LogContents, options: dict[str, Any]) -> EpisodePlan:
    """Choose topics and compute the frame-by-frame sync plan, poses, intrinsics and state."""
    selected = parse_topics(options.get("topics"))  # topics absent from this log are ignored (one flag, many files)
    K_flag = parse_intrinsics(options.get("intrinsics"))
    cams, ignored = plan_cameras(log, c, selected, K_flag)
    state_topic = _pick_state_topic(c, selected, options.get("state_topic"))
    pose_topics = _add_pose_topics(c, cams, selected, options.get("pose_topic"), options.get("pose_frame"))

    stamps: dict[str, np.ndarray] = {}
    order: dict[str, np.ndarray] = {}

    def add_stream(name: str, ns: list[int]) -> None:
        arr = np.asarray(ns, np.int64)
        o = np.argsort(arr, kind="stable")
        stamps[name], order[name] = arr[o], o

    for cam in cams:
        add_stream(cam.topic, c.images[cam.topic].stamps)
        if cam.depth_topic:
            add_stream(cam.depth_topic, c.images[cam.depth_topic].stamps)
    if state_topic:
        add_stream(state_topic, [r.stamp_ns for r in c.joint_states[state_topic]])
    ref = cams[0].topic
    t0 = int(stamps[ref][0])
    secs = {k: (v - t0) / 1e9 for k, v in stamps.items()}
    tol = options.get("sync_tolerance", options.get("tolerance"))
    tol = float(tol) if tol not in (None, "") else default_tolerance(secs[ref])

    # poses through tf, at each camera's own image stamps
    fixed = options.get("fixed_frame") or None
    c.tf.max_extrapolation_ns = int(tol * 1e9)
    pose_meta: dict[str, Any] = {"source": "tf" if not pose_topics else "tf+" + ",".join(pose_topics)}
    with_pose = [cam for cam in cams if cam.frame_id in c.tf.frames]
    if fixed is None and with_pose:
        fixed = c.tf.root(cams[0].frame_id) if cams[0] in with_pose else c.tf.root(with_pose[0].frame_id)
    use_pose = bool(with_pose) and all(fixed in c.tf.frames and c.tf.connected(cam.frame_id, fixed) for cam in cams)
    ref_stamps = stamps[ref]
    pose_ok = np.ones(ref_stamps.size, bool)
    pose_by_cam: dict[str, list] = {}
    if use_pose:
        # a frame whose camera pose cannot be looked up (outside the tf samples) is dropped
        for cam in cams:
            idx = (
                np.arange(ref_stamps.size) if cam.topic == ref else nearest_indices(secs[ref], secs[cam.topic], tol)[0]
            )
            lst = []
            for k in range(ref_stamps.size):
                T = None if idx[k] < 0 else c.tf.lookup(fixed, cam.frame_id, int(stamps[cam.topic][idx[k]]))
                lst.append(T)
                if T is None and idx[k] >= 0:
                    pose_ok[k] = False
            pose_by_cam[cam.name] = lst
        pose_meta.update({"fixed_frame": fixed, "frames": {cam.name: c.tf.chain(cam.frame_id) for cam in cams}})
    else:
        reason = (
            f"camera frame(s) {', '.join(cam.frame_id for cam in cams if cam not in with_pose)} not in tf"
            if len(with_pose) < len(cams)
            else f"no tf chain from {cams[0].frame_id} to {fixed}"
        )
        pose_meta.update({"fixed_frame": None, "reason": reason})
    plan = synchronise(ref, secs, tol, extra_drops={"tf": pose_ok} if use_pose else None)
    report = plan.report
    report["topics"] = {cam.name: cam.topic for cam in cams}

    n = plan.keep.size
    poses = (
        {cam.name: np.stack([pose_by_cam[cam.name][k] for k in plan.keep]) for cam in cams} if use_pose and n else None
    )
    intr: dict[str, np.ndarray] = {}
    for cam in cams:
        cam_stamps = stamps[cam.topic][plan.keep] if cam.topic == ref else stamps[cam.topic][plan.match[cam.topic]]
        if cam.info_topic:
            infos = c.camera_infos[cam.info_topic]
            info_t = np.asarray([r.stamp_ns or 0 for r in infos], np.int64)
            pick = np.abs(info_t[None, :] - cam_stamps[:, None]).argmin(axis=1) if n else np.zeros(0, int)
            intr[cam.name] = np.stack([infos[i].K for i in pick]) if n else np.zeros((0, 3, 3))
        else:
            intr[cam.name] = np.repeat(K_flag[None], n, axis=0)
    state = None
    state_names: list[str] = []
    if state_topic:
        recs = c.joint_states[state_topic]
        state_names = recs[0].names
        rows = []
        for i in order[state_topic][plan.match[state_topic]]:
            r = recs[i]
            if r.names != state_names and set(r.names) >= set(state_names):
                pos = dict(zip(r.names, r.position))
                rows.append(np.asarray([pos[nm] for nm in state_names], np.float32))
            else:
                rows.append(r.position)
        if rows and len({x.size for x in rows}) != 1:
            raise SourceError(f"{log.path}: topic {state_topic}: JointState vectors change length")
        state = np.stack(rows) if rows else None

    meta = {
        "bag": str(log.path),
        "storage": log.storage,
        "cameras": {
            cam.name: {
                "topic": cam.topic,
                "frame_id": cam.frame_id,
                "encoding": c.images[cam.topic].encoding,
                "depth_topic": cam.depth_topic,
                "depth_encoding": c.images[cam.depth_topic].encoding if cam.depth_topic else None,
                "camera_info_topic": cam.info_topic,
                "intrinsics_from": "CameraInfo" if cam.info_topic else "--intrinsics",
                "distortion": (
                    {
                        "model": c.camera_infos[cam.info_topic][0].distortion_model,
                        "D": c.camera_infos[cam.info_topic][0].D,
                    }
                    if cam.info_topic
                    else None
                ),
            }
            for cam in cams
        },
        "state_topic": state_topic,
        "state_names": state_names,
        "pose": pose_meta,
        "tf_topics": c.tf_topics,
        "ignored_image_topics": ignored,
        "topics": {t: {"type": ty, "messages": c.counts.get(t, 0)} for t, ty in sorted(c.types.items())},
        "sync": report,
    }
    return EpisodePlan(cams, stamps, order, plan.keep, plan.match, poses, intr, state, report, meta)


# ----- pass 2: frames ----------------------------------------------------------------------


def iter_frames(log: MessageLog, plan: EpisodePlan) -> Iterator[FrameData]:
    """Decode the planned images (second pass) and yield synchronized frames in time order."""
    ref = plan.cameras[0].topic
    n = plan.keep.size
    need: dict[str, dict[int, list[int]]] = defaultdict(lambda: defaultdict(list))  # topic -> msg index -> frames
    parts: list[dict[tuple[str, str], tuple[str, int]]] = []  # frame -> (camera, rgb|depth) -> (topic, msg index)
    for k in range(n):
        p = {}
        for cam in plan.cameras:
            pos = plan.keep[k] if cam.topic == ref else plan.match[cam.topic][k]
            p[(cam.name, "rgb")] = (cam.topic, int(plan.order[cam.topic][pos]))
            if cam.depth_topic:
                p[(cam.name, "depth")] = (
                    cam.depth_topic,
                    int(plan.order[cam.depth_topic][plan.match[cam.depth_topic][k]]),
                )
        for topic, i in p.values():
            need[topic][i].append(k)
        parts.append(p)
    last_use = {(t, i): max(ks) for t, d in need.items() for i, ks in d.items()}
    cache: dict[tuple[str, int], np.ndarray] = {}
    t0 = plan.stamps[ref][plan.keep[0]] if n else 0
    nxt = 0

    def ready(k: int) -> bool:
        return all(v in cache for v in parts[k].values())

    def frame(k: int) -> FrameData:
        rgb, depth = {}, {}
        for (cam, kind), key in parts[k].items():
            (rgb if kind == "rgb" else depth)[cam] = cache[key]
        return FrameData(
            timestamp=float(plan.stamps[ref][plan.keep[k]] - t0) / 1e9,
            rgb=rgb,
            depth=depth or None,
            intrinsics={cam.name: plan.intrinsics[cam.name][k] for cam in plan.cameras},
            pose={cam.name: plan.poses[cam.name][k] for cam in plan.cameras} if plan.poses else None,
            state=None if plan.state is None else plan.state[k],
        )

    try:
        for topic, i, log_ns, rec in log.messages(set(need)):
            if i not in need[topic]:
                continue
            cache[(topic, i)] = _decode(log, topic, i, log_ns, rec)
            while nxt < n and ready(nxt):
                yield frame(nxt)
                for key in parts[nxt].values():
                    if last_use[key] <= nxt:
                        cache.pop(key, None)
                nxt += 1
        if nxt < n:
            raise SourceError(
                f"{log.path}: {n - nxt} planned frame(s) missing in the second read (the bag changed while reading?)"
            )
    finally:
        log.close()


# ----- trajectories (poses and tf of bags without images) ----------------------------------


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
    recs = [rec for _, _, _, rec in log.messages({topic})]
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
    """A bag's trajectory: of a pose topic, or of the tf chain parent <- child."""
    return trajectory_from_log(RosbagLog(path), topic, parent, child)


# ----- the source ----------------------------------------------------------------------------


def build_episode(log: MessageLog, source: str, uri: str, checksum: Future, options: dict[str, Any]) -> EpisodeData:
    """Scan a log, plan its episode and return it with a lazy frame iterator (closes the log when done).

    `checksum` is the file's checksum being computed on another thread while the log is scanned.
    """
    try:
        types = log.topics()
        if not any(log.role(ty) == "image" for ty in types.values()):  # say so before reading the whole log
            listing = ", ".join(f"{t} ({ty})" for t, ty in sorted(types.items())) or "none"
            raise SourceError(f"no image topic in {log.path}; topics: {listing}")
        contents = scan_log(log)
        plan = plan_episode(log, contents, options)
        source_checksum = checksum.result()
    except BaseException:
        log.close()
        raise
    if plan.keep.size == 0:
        log.close()
        raise SourceError(f"{log.path}: no frame left after synchronisation ({format_sync_report(plan.report)})")
    if options.get("report", True):
        from tqdm import tqdm

        tqdm.write(f"{log.path}: {format_sync_report(plan.report)}", file=sys.stderr)
    ref = plan.stamps[plan.cameras[0].topic][plan.keep]
    fps = (1e9 / float(np.median(np.diff(ref)))) if ref.size > 1 else 1.0
    return EpisodeData(
        name=Path(log.path).stem if Path(log.path).is_file() else Path(log.path).name,
        cameras=[cam.name for cam in plan.cameras],
        frames=iter_frames(log, plan),
        fps=round(fps, 6),
        source=source,
        source_uri=uri,
        source_checksum=source_checksum,
        embodiment=options.get("embodiment") or "robot",
        robot_type=options.get("robot_type") or "",
        task=options.get("task") or "",
        meta={"converter": CONVERTER, **plan.meta},
    )


class RosbagSource(Source):
    """ROS 1 .bag files and ROS 2 bag folders (sqlite3, mcap) through rosbags: one episode per bag."""

    kind = "rosbag"
    description = "ROS 1 .bag and ROS 2 bags (sqlite3/mcap): images, depth, CameraInfo, JointState, tf, poses"

    @classmethod
    def can_read(cls, uri: str) -> bool:
        p = Path(uri)
        if p.is_file():  # a .db3 / .mcap inside a ROS 2 bag folder stands for the folder
            return p.suffix == ".bag" or (p.suffix in (".db3", ".mcap") and (p.parent / "metadata.yaml").exists())
        return p.is_dir() and (p / "metadata.yaml").exists()

    def _path(self) -> str:
        p = Path(self.uri)
        if p.suffix in (".db3", ".mcap") and (p.parent / "metadata.yaml").exists():
            return str(p.parent)
        if not p.exists():
            raise SourceError(f"{self.uri}: no such file or directory")
        return str(p)

    def checksum(self) -> str:
        return file_checksum(self._path())

    def episodes(self) -> Iterator[EpisodeData]:
        path = self._path()
        checksum = in_background(file_checksum, path)
        yield build_episode(RosbagLog(path), self.kind, path, checksum, self.options)


# ----- writing: real bags of the synthetic tabletop scenes (tests, demos, benchmarks) -----

#: Joint names of the tabletop gripper state (datasets4d.sources.tabletop: x, y, z, yaw, opening).
TABLETOP_JOINTS = ["gripper_x", "gripper_y", "gripper_z", "gripper_yaw", "gripper_opening"]


def _static_mount(i: int) -> np.ndarray:
    """A fixed link <- optical-frame mount per camera (so poses go through a two-hop tf chain)."""
    from datasets4d.sources.ros.messages import quat_to_matrix

    T = np.eye(4)
    a = 0.3 + 0.2 * i
    T[:3, :3] = quat_to_matrix(0.0, 0.0, np.sin(a / 2), np.cos(a / 2))
    T[:3, 3] = [0.05 + 0.01 * i, -0.02, 0.1]
    return T


def write_tabletop_bag(
    path: str,
    storage: str,
    cameras: dict[str, list],
    fps: float,
    encodings: dict[str, str] | None = None,
    depth_encodings: dict[str, str | None] | None = None,
    camera_info: bool | set[str] = True,
    joint_states: bool = True,
    drop: dict[str, list[int]] | None = None,
    offsets_ms: dict[str, float] | None = None,
    t0_ns: int = 1_700_000_000 * 10**9,
    compress: bool = False,
) -> dict[str, Any]:
    """Write rendered tabletop frames as a real bag with the rosbags writer.

    storage: "ros1" (.bag), "sqlite3" or "mcap" (ROS 2 bag folders). cameras: name ->
    TabletopFrames (see tabletop.render_episode). Colour encodings: rgb8, bgr8, rgba8,
    mono8, jpeg, png, or any other string (the RGB bytes written under that name); depth:
    16UC1, 32FC1, compressedDepth/16UC1, compressedDepth/32FC1 or None. Each camera gets
    CameraInfo, a tf chain world <- NAME_link (dynamic, at its image stamps) <- NAME_optical_frame
    (static); /joint_states carries the gripper state 4 ms after each frame plus one extra
    message between frames (which sync leaves unused). `drop` leaves out image messages by
    frame index; `offsets_ms` shifts a camera's stamps. Returns the topics and stamps written.
    """
    import cv2
    from rosbags.typesys import Stores, get_typestore

    from datasets4d.sources.ros.messages import MessageBuilder, encode_compressed_depth

    ros1 = storage == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    mb = MessageBuilder(ts)
    names = list(cameras)
    encodings = {c: "rgb8" for c in names} | (encodings or {})
    depth_encodings = {c: ("32FC1" if i == 0 else "16UC1") for i, c in enumerate(names)} | (depth_encodings or {})
    offsets_ms = {c: (0.0 if i == 0 else 3.0) for i, c in enumerate(names)} | (offsets_ms or {})
    drop = drop or {}
    period = int(round(1e9 / fps))
    msgs: list[tuple[int, str, Any]] = []  # (log time, topic, message)
    static = []
    stamps: dict[str, list[int]] = {}
    for ci, cam in enumerate(names):
        frame_id, link = f"{cam}_optical_frame", f"{cam}_link"
        mount = _static_mount(ci)
        static.append(mb.transform(mount, t0_ns, link, frame_id))
        enc, denc = encodings[cam], depth_encodings[cam]
        stamps[cam] = []
        for i, f in enumerate(cameras[cam]):
            t = t0_ns + i * period + int(offsets_ms[cam] * 1e6)
            msgs.append(
                (t + 500_000, "/tf", mb.tf_message([mb.transform(f.pose @ np.linalg.inv(mount), t, "world", link)]))
            )
            if camera_info is True or (camera_info and cam in camera_info):
                msgs.append(
                    (
                        t + 1_000_000,
                        f"/{cam}/camera_info",
                        mb.camera_info(f.intrinsics, f.rgb.shape[1], f.rgb.shape[0], t, frame_id),
                    )
                )
            if i in drop.get(cam, []):
                continue
            stamps[cam].append(t)
            if enc in ("jpeg", "png"):
                ok, data = cv2.imencode("." + enc, cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR))
                msgs.append(
                    (
                        t + 1_000_000,
                        f"/{cam}/image_raw/compressed",
                        mb.compressed_image(f"rgb8; {enc} compressed bgr8", data.tobytes(), t, frame_id),
                    )
                )
            else:
                msgs.append((t + 1_000_000, f"/{cam}/image_raw", mb.image(f.rgb, enc, t, frame_id)))
            if denc and denc.startswith("compressedDepth/"):
                fmt, data = encode_compressed_depth(f.depth, denc.split("/")[1])
                msgs.append(
                    (
                        t + 1_000_000,
                        f"/{cam}/depth/image_raw/compressedDepth",
                        mb.compressed_image(fmt, data, t, frame_id),
                    )
                )
            elif denc:
                msgs.append((t + 1_000_000, f"/{cam}/depth/image_raw", mb.image(f.depth, denc, t, frame_id)))
    if joint_states:
        ref = cameras[names[0]]
        for i, f in enumerate(ref):
            t = t0_ns + i * period + 4_000_000
            msgs.append((t, "/joint_states", mb.joint_state(TABLETOP_JOINTS, f.state, t)))
            msgs.append(
                (t + period // 2, "/joint_states", mb.joint_state(TABLETOP_JOINTS, f.state + 100.0, t + period // 2))
            )
    msgs.append((t0_ns, "/tf_static", mb.tf_message(static)))
    msgs.sort(key=lambda m: m[0])
    _write_bag(path, storage, ts, msgs, compress)
    return {"stamps": stamps, "topics": sorted({m[1] for m in msgs}), "messages": len(msgs)}


def _write_bag(path: str, storage: str, ts: Any, msgs: list[tuple[int, str, Any]], compress: bool) -> None:
    from datasets4d.sources.ros.messages import MessageBuilder

    mb = MessageBuilder(ts)
    if storage == "ros1":
        from rosbags.rosbag1 import Writer as Writer1

        writer = Writer1(path)
        if compress:
            writer.set_compression(Writer1.CompressionFormat.LZ4)
    else:
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2

        plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
        writer = Writer2(path, version=9, storage_plugin=plugin)
    conns: dict[str, Any] = {}
    with writer:
        for t, topic, msg in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msg.__msgtype__, typestore=ts)
            writer.write(conns[topic], t, mb.serialize(msg))
