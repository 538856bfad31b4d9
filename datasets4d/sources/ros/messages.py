"""ROS message conversion shared by the rosbag, mcap and zenoh sources.

Messages are read by attribute (rosbags dataclasses, mcap-ros2 decoded objects), so ROS 1
and ROS 2 layouts both work (ROS 1 CameraInfo spells ``K``, ROS 2 ``k``). Also here: the
tf tree (camera pose = world <- camera through the chain of transforms), and nearest-
timestamp synchronisation of several topics against a reference topic.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

import cv2
import numpy as np

from datasets4d.errors import SourceError


class UnsupportedEncoding(SourceError):
    """An image topic uses a pixel encoding or compression this converter cannot decode."""


#: Encodings of sensor_msgs/Image read as colour (-> RGB uint8) and as depth (-> metres).
COLOUR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "8uc1", "8uc3")
DEPTH_ENCODINGS = ("16uc1", "32fc1")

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


def _bytes(data: Any) -> np.ndarray:
    if isinstance(data, np.ndarray):
        return data.view(np.uint8).ravel()
    return np.frombuffer(bytes(data), np.uint8)


# ----- records: what the sources keep of each message -------------------------------------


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
    stamp_ns: int
    frame_id: str
    K: np.ndarray  # 3x3 float64
    width: int
    height: int
    distortion_model: str = ""
    D: list[float] = field(default_factory=list)


@dataclass
class JointStateRecord:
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


# ----- images ------------------------------------------------------------------------------


def decode_raw_image(
    encoding: str, height: int, width: int, step: int, data: Any, bigendian: bool = False
) -> np.ndarray:
    """sensor_msgs/Image (or foxglove.RawImage) pixels -> RGB uint8 or depth float32 metres.

    16UC1 is depth in millimetres, 32FC1 depth in metres (NaN/inf/negative -> 0 = invalid).
    Row padding (step > width * bytes per pixel) is dropped.
    """
    enc = encoding.lower()
    buf = _bytes(data)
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
    raise UnsupportedEncoding(
        f"pixel encoding {encoding!r} is not supported (supported: {', '.join(COLOUR_ENCODINGS + DEPTH_ENCODINGS)})"
    )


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


def is_depth_encoding(encoding: str) -> bool:
    """Whether an Image encoding or CompressedImage format carries depth."""
    enc = encoding.lower()
    return enc in DEPTH_ENCODINGS or "compresseddepth" in enc.replace(" ", "")


def decode_compressed_image(fmt: str, data: Any) -> np.ndarray:
    """sensor_msgs/CompressedImage -> RGB uint8 (jpeg, png) or depth float32 m (compressedDepth).

    `fmt` is image_transport's format string: "jpeg", "png", "bgr8; jpeg compressed bgr8",
    "16UC1; compressedDepth png", "32FC1; compressedDepth png", ...
    """
    buf = _bytes(data)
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


#: compressed_depth_image_transport puts this header before the PNG: int32 format, float32 depthParam[2].
COMPRESSED_DEPTH_HEADER = 12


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


def encode_compressed_depth(
    depth_m: np.ndarray, encoding: str = "32FC1", depth_max: float = 10.0, quantization: float = 100.0
) -> tuple[str, bytes]:
    """The inverse of :func:`decode_compressed_depth` (as compressed_depth_image_transport encodes);
    returns (format string, data). Used by tests and the zenoh test publisher.
    """
    depth_m = np.asarray(depth_m, np.float32)
    if encoding.upper() == "16UC1":
        q = np.clip(np.rint(depth_m * 1000.0), 0, 65535).astype(np.uint16)
        header = np.array([0], "<i4").tobytes() + np.zeros(2, "<f4").tobytes()
    else:
        a = np.float32(quantization * (quantization + 1.0))
        b = np.float32(1.0 - a / depth_max)
        with np.errstate(divide="ignore"):
            q = np.where((depth_m > 0) & (depth_m < depth_max), a / depth_m + b, 0).astype(np.uint16)
        header = np.array([0], "<i4").tobytes() + np.array([a, b], "<f4").tobytes()
    ok, png = cv2.imencode(".png", q)
    assert ok
    return f"{encoding.upper()}; compressedDepth png", header + png.tobytes()


def image_record(msg: Any, compressed: bool) -> ImageRecord:
    """ImageRecord of a sensor_msgs/Image or CompressedImage (decoding deferred)."""
    t = stamp_ns(msg.header.stamp)
    frame = clean_frame(msg.header.frame_id)
    if compressed:
        fmt = str(msg.format)
        return ImageRecord(t, frame, is_depth_encoding(fmt), fmt, lambda: decode_compressed_image(fmt, msg.data))
    enc = str(msg.encoding)
    if enc.lower() not in COLOUR_ENCODINGS + DEPTH_ENCODINGS:
        raise UnsupportedEncoding(
            f"pixel encoding {enc!r} is not supported (supported: {', '.join(COLOUR_ENCODINGS + DEPTH_ENCODINGS)})"
        )
    return ImageRecord(
        t,
        frame,
        is_depth_encoding(enc),
        enc,
        lambda: decode_raw_image(enc, int(msg.height), int(msg.width), int(msg.step), msg.data, bool(msg.is_bigendian)),
    )


# ----- calibration, joints, transforms -----------------------------------------------------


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


def quat_to_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    """Rotation matrix of a quaternion (normalised first)."""
    q = np.array([w, x, y, z], np.float64)
    n = np.linalg.norm(q)
    if n == 0:
        raise SourceError("zero quaternion in a transform")
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(x, y, z, w) of a rotation matrix, w >= 0."""
    m = np.asarray(R, np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def rigid_matrix(translation: Any, rotation: Any) -> np.ndarray:
    """4x4 from geometry_msgs Vector3/Point and Quaternion (attribute access)."""
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(float(rotation.x), float(rotation.y), float(rotation.z), float(rotation.w))
    T[:3, 3] = [float(translation.x), float(translation.y), float(translation.z)]
    return T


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


# ----- tf tree -----------------------------------------------------------------------------


def interpolate_transform(Ta: np.ndarray, Tb: np.ndarray, alpha: float) -> np.ndarray:
    """Linear interpolation of translation and slerp of rotation, as tf2 does between samples."""
    if alpha <= 0:
        return Ta
    if alpha >= 1:
        return Tb
    qa, qb = matrix_to_quat(Ta[:3, :3]), matrix_to_quat(Tb[:3, :3])
    dot = float(np.dot(qa, qb))
    if dot < 0:
        qb, dot = -qb, -dot
    if dot > 0.9995:
        q = qa + alpha * (qb - qa)
    else:
        theta = np.arccos(dot)
        q = (np.sin((1 - alpha) * theta) * qa + np.sin(alpha * theta) * qb) / np.sin(theta)
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(*q)
    T[:3, 3] = (1 - alpha) * Ta[:3, 3] + alpha * Tb[:3, 3]
    return T


class TfTree:
    """Transforms between frames over time, from tf, tf_static and pose topics.

    Each frame has one parent; a dynamic edge keeps its time-sorted samples and is
    interpolated between them (held at its ends for up to `max_extrapolation_ns`),
    a static edge holds for all time.
    """

    def __init__(self, max_extrapolation_ns: int = 0) -> None:
        self.parent: dict[str, str] = {}
        self.static: dict[str, np.ndarray] = {}
        self.samples: dict[str, tuple[list[int], list[np.ndarray]]] = {}
        self.sources: dict[str, str] = {}
        self.max_extrapolation_ns = max_extrapolation_ns

    def add(self, rec: TransformRecord, static: bool = False, source: str = "/tf") -> None:
        """Add one parent <- child sample; a frame given two different parents is an error."""
        old = self.parent.get(rec.child)
        if old is not None and old != rec.parent:
            raise SourceError(
                f"tf: frame {rec.child!r} has two parents: {old!r} (from {self.sources[rec.child]}) and {rec.parent!r} (from {source})"
            )
        self.parent[rec.child] = rec.parent
        self.sources.setdefault(rec.child, source)
        if static:
            self.static[rec.child] = rec.T
            return
        times, mats = self.samples.setdefault(rec.child, ([], []))
        if times and rec.stamp_ns < times[-1]:
            i = bisect.bisect_right(times, rec.stamp_ns)
            times.insert(i, rec.stamp_ns)
            mats.insert(i, rec.T)
        else:
            times.append(rec.stamp_ns)
            mats.append(rec.T)

    @property
    def frames(self) -> set[str]:
        return set(self.parent) | set(self.parent.values())

    def chain(self, frame: str) -> list[str]:
        """The frame and its ancestors up to the root."""
        out = [frame]
        while out[-1] in self.parent:
            out.append(self.parent[out[-1]])
            if len(out) > 1000:
                raise SourceError(f"tf: cycle through frame {frame!r}")
        return out

    def root(self, frame: str) -> str:
        return self.chain(frame)[-1]

    def edge(self, child: str, t_ns: int) -> np.ndarray | None:
        """Parent <- child at time t, or None when t is outside the samples (beyond the extrapolation)."""
        if child in self.static:
            return self.static[child]
        times, mats = self.samples[child]
        i = bisect.bisect_left(times, t_ns)
        if i < len(times) and times[i] == t_ns:
            return mats[i]
        if i == 0:
            return mats[0] if times[0] - t_ns <= self.max_extrapolation_ns else None
        if i == len(times):
            return mats[-1] if t_ns - times[-1] <= self.max_extrapolation_ns else None
        alpha = (t_ns - times[i - 1]) / (times[i] - times[i - 1])
        return interpolate_transform(mats[i - 1], mats[i], alpha)

    def to_ancestor(self, frame: str, ancestor: str, t_ns: int) -> np.ndarray | None:
        T = np.eye(4)
        for child in self.chain(frame):
            if child == ancestor:
                return T
            E = self.edge(child, t_ns)
            if E is None:
                return None
            T = E @ T
        return None

    def lookup(self, target: str, source: str, t_ns: int) -> np.ndarray | None:
        """Target <- source at t (maps points in `source` coordinates into `target`), or None."""
        a, b = self.chain(source), self.chain(target)
        common = next((f for f in a if f in set(b)), None)
        if common is None:
            return None
        T_common_source = self.to_ancestor(source, common, t_ns)
        T_common_target = self.to_ancestor(target, common, t_ns)
        if T_common_source is None or T_common_target is None:
            return None
        return np.linalg.inv(T_common_target) @ T_common_source

    def connected(self, a: str, b: str) -> bool:
        return self.root(a) == self.root(b)

    def sample_times(self, target: str, source: str) -> list[int]:
        """The times of the dynamic samples along the chain between two frames (merged)."""
        out: set[int] = set()
        for f in set(self.chain(source)) ^ set(self.chain(target)):
            if f in self.samples:
                out.update(self.samples[f][0])
        return sorted(out)


# ----- synchronisation ---------------------------------------------------------------------


def nearest_indices(reference: np.ndarray, times: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """For each reference time, the index of the nearest time in `times` (sorted) and |dt|;
    -1 where nothing lies within `tolerance`.
    """
    reference = np.asarray(reference, np.float64)
    times = np.asarray(times, np.float64)
    if times.size == 0:
        return np.full(reference.shape, -1, np.int64), np.full(reference.shape, np.inf)
    right = np.clip(np.searchsorted(times, reference), 0, times.size - 1)
    left = np.clip(right - 1, 0, times.size - 1)
    pick = np.where(np.abs(times[left] - reference) <= np.abs(times[right] - reference), left, right)
    dt = np.abs(times[pick] - reference)
    return np.where(dt <= tolerance, pick, -1), dt


@dataclass
class SyncPlan:
    """Which message of each stream goes with each kept reference frame, and what was lost."""

    reference: str
    tolerance_s: float
    keep: np.ndarray  # indices of kept reference messages
    match: dict[str, np.ndarray]  # stream -> message index per kept frame
    report: dict[str, Any]


def synchronise(
    reference: str, streams: dict[str, np.ndarray], tolerance_s: float, extra_drops: dict[str, np.ndarray] | None = None
) -> SyncPlan:
    """Nearest-timestamp sync of every stream against `reference` (times in seconds, sorted).

    A reference frame is kept only when every stream has a message within the tolerance
    (and no `extra_drops` mask drops it); the report counts the frames dropped per stream
    and the messages of each stream that no kept frame used.
    """
    ref_t = np.asarray(streams[reference], np.float64)
    ok = np.ones(ref_t.size, bool)
    picks: dict[str, np.ndarray] = {}
    dropped_by: dict[str, int] = {}
    max_offset: dict[str, float] = {}
    for name, times in streams.items():
        if name == reference:
            continue
        idx, dt = nearest_indices(ref_t, times, tolerance_s)
        picks[name] = idx
        dropped_by[name] = int((idx < 0).sum())
        ok &= idx >= 0
        good = dt[idx >= 0]
        max_offset[name] = round(float(good.max()), 6) if good.size else None
    for name, mask in (extra_drops or {}).items():
        dropped_by[name] = int((~mask).sum())
        ok &= mask
    keep = np.flatnonzero(ok)
    match = {name: idx[keep] for name, idx in picks.items()}
    unused = {name: int(len(streams[name]) - np.unique(m).size) for name, m in match.items()}
    report = {
        "reference": reference,
        "tolerance_s": tolerance_s,
        "messages": {name: int(len(t)) for name, t in streams.items()},
        "frames": int(keep.size),
        "dropped_frames": int(ref_t.size - keep.size),
        "unmatched_by_stream": dropped_by,
        "unused_messages": unused,
        "max_offset_s": max_offset,
    }
    return SyncPlan(reference, tolerance_s, keep, match, report)


def default_tolerance(reference_times_s: Iterable[float]) -> float:
    """Half the median period of the reference stream: every frame has at most one nearest partner."""
    t = np.asarray(list(reference_times_s), np.float64)
    if t.size < 2:
        return 0.05
    return float(np.median(np.diff(t))) / 2


def format_sync_report(report: dict[str, Any]) -> str:
    """One line: frames kept, dropped per stream, unused messages."""
    dropped = ", ".join(f"{k} {v}" for k, v in report["unmatched_by_stream"].items() if v) or "none"
    unused = ", ".join(f"{k} {v}" for k, v in report["unused_messages"].items() if v) or "none"
    return (
        f"sync on {report['reference']} (tolerance {report['tolerance_s'] * 1000:.1f} ms): {report['frames']} frames kept, "
        f"{report['dropped_frames']} dropped (unmatched: {dropped}); unused messages: {unused}"
    )


# ----- building messages (the writing side: test bags, the zenoh test publisher) ----------


class MessageBuilder:
    """Builds sensor_msgs / tf2_msgs messages from numpy with a rosbags typestore (ROS 1 or ROS 2).

    `serialize` gives ROS 1 wire bytes for a ROS 1 store and CDR for a ROS 2 store.
    """

    def __init__(self, typestore: Any) -> None:
        self.ts = typestore
        if "tf2_msgs/msg/TFMessage" not in typestore.types:  # the ROS 1 Noetic store lacks tf2_msgs
            from rosbags.typesys import get_types_from_msg

            typestore.register(
                get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
            )
        self.T = typestore.types
        self.ros1 = "seq" in self.T["std_msgs/msg/Header"].__dataclass_fields__

    def header(self, stamp: int, frame_id: str) -> Any:
        t = self.T["builtin_interfaces/msg/Time"](sec=stamp // 1_000_000_000, nanosec=stamp % 1_000_000_000)
        if self.ros1:
            return self.T["std_msgs/msg/Header"](seq=0, stamp=t, frame_id=frame_id)
        return self.T["std_msgs/msg/Header"](stamp=t, frame_id=frame_id)

    def image(self, array: np.ndarray, encoding: str, stamp: int, frame_id: str) -> Any:
        """rgb8/bgr8/rgba8/mono8 from an RGB uint8 image; 16UC1 (mm) / 32FC1 (m) from depth in metres."""
        enc = encoding.lower()
        a = np.asarray(array)
        if enc == "rgb8":
            px = a
        elif enc == "bgr8":
            px = a[..., ::-1]
        elif enc == "rgba8":
            px = np.concatenate([a, np.full(a.shape[:2] + (1,), 255, np.uint8)], axis=2)
        elif enc == "mono8":
            px = a if a.ndim == 2 else a[..., 0]
        elif enc == "16uc1":
            px = np.clip(np.rint(a * 1000.0), 0, 65535).astype("<u2")
        elif enc == "32fc1":
            px = a.astype("<f4")
        else:  # any other encoding: the caller's raw bytes, as is (e.g. to test unsupported ones)
            px = a
        px = np.ascontiguousarray(px)
        h, w = px.shape[:2]
        return self.T["sensor_msgs/msg/Image"](
            header=self.header(stamp, frame_id),
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=0,
            step=px.nbytes // h,
            data=px.view(np.uint8).ravel(),
        )

    def compressed_image(self, fmt: str, data: bytes, stamp: int, frame_id: str) -> Any:
        return self.T["sensor_msgs/msg/CompressedImage"](
            header=self.header(stamp, frame_id), format=fmt, data=np.frombuffer(data, np.uint8).copy()
        )

    def camera_info(self, K: np.ndarray, width: int, height: int, stamp: int, frame_id: str) -> Any:
        K = np.asarray(K, np.float64).reshape(3, 3)
        P = np.zeros((3, 4))
        P[:, :3] = K
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        arrays = {"d": np.zeros(5), "k": K.ravel(), "r": np.eye(3).ravel(), "p": P.ravel()}
        if self.ros1:
            arrays = {k.upper(): v for k, v in arrays.items()}
        return self.T["sensor_msgs/msg/CameraInfo"](
            header=self.header(stamp, frame_id),
            height=height,
            width=width,
            distortion_model="plumb_bob",
            binning_x=0,
            binning_y=0,
            roi=roi,
            **arrays,
        )

    def joint_state(self, names: list[str], position: np.ndarray, stamp: int) -> Any:
        pos = np.asarray(position, np.float64)
        return self.T["sensor_msgs/msg/JointState"](
            header=self.header(stamp, ""), name=list(names), position=pos, velocity=np.zeros(0), effort=np.zeros(0)
        )

    def transform(self, T: np.ndarray, stamp: int, parent: str, child: str) -> Any:
        q = matrix_to_quat(T[:3, :3])
        tr = self.T["geometry_msgs/msg/Transform"](
            translation=self.T["geometry_msgs/msg/Vector3"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            rotation=self.T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
        )
        return self.T["geometry_msgs/msg/TransformStamped"](
            header=self.header(stamp, parent), child_frame_id=child, transform=tr
        )

    def tf_message(self, transforms: list[Any]) -> Any:
        return self.T["tf2_msgs/msg/TFMessage"](transforms=transforms)

    def pose_stamped(self, T: np.ndarray, stamp: int, frame_id: str) -> Any:
        q = matrix_to_quat(T[:3, :3])
        pose = self.T["geometry_msgs/msg/Pose"](
            position=self.T["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            orientation=self.T["geometry_msgs/msg/Quaternion"](
                x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
            ),
        )
        return self.T["geometry_msgs/msg/PoseStamped"](header=self.header(stamp, frame_id), pose=pose)

    def serialize(self, msg: Any) -> bytes:
        if self.ros1:
            return bytes(self.ts.serialize_ros1(msg, msg.__msgtype__))
        return bytes(self.ts.serialize_cdr(msg, msg.__msgtype__))
