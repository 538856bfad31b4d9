"""Live recording from zenoh: subscribe to `KEYEXPR/**`, synchronise, and yield episodes as frames arrive.

Keys under KEYEXPR (see FORMAT.md, "Live recording (zenoh)"):

    KEYEXPR/<camera>/image        colour: CDR sensor_msgs/Image or CompressedImage, or a raw frame
    KEYEXPR/<camera>/depth        depth:  CDR Image (16UC1 mm, 32FC1 m) or CompressedImage (compressedDepth), or raw
    KEYEXPR/<camera>/camera_info  CDR sensor_msgs/CameraInfo (optional; else --intrinsics, else none)
    KEYEXPR/joint_states          CDR sensor_msgs/JointState, or a raw float32 vector

A CDR payload's ROS type comes from the sample's encoding schema
(`application/cdr;sensor_msgs/msg/Image`) or, without one, from the key's last segment.
A raw frame starts with the 28-byte header RAW_HEADER (magic b"D4DF").

Samples land in one bounded queue per key, filled by zenoh's threads: when a queue is full
its oldest sample is dropped and counted. The recording thread decodes them and builds
frames on the first camera's timestamps (nearest message of every other stream within the
tolerance; a frame missing one is dropped and counted), after waiting for the other streams
to pass the frame's time or `latency_s` of wall time.

`python -m datasets4d.sources.zenoh.recorder publish ...` is a test publisher of rendered
tabletop frames.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import struct
import sys
import threading
import time
from collections import defaultdict, deque
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any, Iterator

import numpy as np

from datasets4d.errors import SourceError
from datasets4d.format.records import EpisodeData, FrameData
from datasets4d.sources.ros.messages import (
    camera_info_record,
    decode_compressed_image,
    decode_raw_image,
    joint_state_record,
    stamp_ns,
)

CONVERTER = "zenoh-record 1.0"

#: Raw frame header, little-endian: magic, version, kind, reserved, stamp (ns, UNIX epoch), height, width, channels.
RAW_HEADER = struct.Struct("<4sBBHqIII")
RAW_MAGIC = b"D4DF"
RAW_VERSION = 1
RAW_KINDS = {1: "rgb8", 2: "16UC1", 3: "32FC1", 4: "state"}
RAW_KIND_IDS = {v: k for k, v in RAW_KINDS.items()}

#: CDR type by the key's last segment, when the sample's encoding names no schema.
DEFAULT_TYPES = {
    "image": "sensor_msgs/msg/Image",
    "depth": "sensor_msgs/msg/Image",
    "compressed": "sensor_msgs/msg/CompressedImage",
    "camera_info": "sensor_msgs/msg/CameraInfo",
    "joint_states": "sensor_msgs/msg/JointState",
}


def zenoh_config(connect: list[str] | None = None, listen: list[str] | None = None, multicast: bool = False):
    """A peer-mode zenoh config; multicast and gossip scouting off unless asked (loopback tests)."""
    import zenoh

    cfg: dict[str, Any] = {
        "mode": "peer",
        "scouting": {"multicast": {"enabled": multicast}, "gossip": {"enabled": multicast}},
    }
    if connect:
        cfg["connect"] = {"endpoints": list(connect)}
    if listen:
        cfg["listen"] = {"endpoints": list(listen)}
    return zenoh.Config.from_json5(json.dumps(cfg))


def encode_raw(kind: str, array: np.ndarray, stamp: int) -> bytes:
    """A raw frame: RAW_HEADER then the little-endian pixels (rgb8 HxWx3 uint8, 16UC1 uint16 mm,
    32FC1 float32 m; depth `array`s are in metres) or the float32 state vector.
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


# ----- the recorder ------------------------------------------------------------------------


@dataclass
class StreamStats:
    received: int = 0
    dropped_buffer_full: int = 0
    decode_errors: int = 0
    unmatched: int = 0  # reference frames dropped because this stream had nothing near
    encoding: str = ""


@dataclass
class Decoded:
    stamp: int
    value: Any  # RGB uint8 / depth float32 / state float32 / K 3x3


class ZenohRecorder:
    """Subscribes to KEYEXPR/** and turns what arrives into synchronized episodes."""

    def __init__(
        self,
        keyexpr: str,
        config: Any = None,
        buffer: int = 64,
        tolerance_s: float | None = None,
        latency_s: float = 1.0,
        settle_s: float = 0.5,
        intrinsics: np.ndarray | None = None,
        episode_seconds: float | None = None,
    ) -> None:
        self.key = keyexpr.strip("/")
        self.config = config
        self.buffer = buffer
        self.tolerance_s = tolerance_s
        self.latency_s = latency_s
        self.settle_s = settle_s
        self.intrinsics = intrinsics
        self.episode_seconds = episode_seconds
        self._queues: dict[str, deque] = {}
        self._lock = threading.Condition()
        self._stop = threading.Event()
        self.stats: dict[str, StreamStats] = defaultdict(StreamStats)
        self.recent: dict[str, deque[Decoded]] = {}
        self.latest_k: dict[str, np.ndarray] = {}
        self.pending: deque[tuple[str, Decoded, float]] = (
            deque()
        )  # (stream name, image, arrival): frames waiting for partners
        self._roles: dict[str, str] = {}  # stream name ("cam0/rgb", "state") -> key suffix
        self.layout: dict[str, Any] | None = None
        self.first_arrival: float | None = None
        self.late_streams: set[str] = set()
        self.out_of_order = 0
        self.frames_emitted = 0
        self._last_stamp: int | None = None
        self._carry: tuple[str, Decoded, float] | None = None  # a reference frame that starts the next episode
        self._typestore = None
        self.session = None

    # ----- zenoh side (its threads) -----

    def start(self) -> None:
        import zenoh

        try:
            self.session = zenoh.open(self.config if self.config is not None else zenoh_config())
        except Exception as e:
            raise SourceError(f"zenoh: cannot open a session: {e}") from None
        self._sub = self.session.declare_subscriber(f"{self.key}/**", self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        stream = key[len(self.key) + 1 :] if key.startswith(self.key + "/") else key
        item = (sample.payload.to_bytes(), str(sample.encoding), time.monotonic())
        with self._lock:
            q = self._queues.get(stream)
            if q is None:
                q = self._queues[stream] = deque()
            if len(q) >= self.buffer:
                q.popleft()  # bounded: the oldest sample goes, and is counted
                self.stats[stream].dropped_buffer_full += 1
            q.append(item)
            self.stats[stream].received += 1
            self._lock.notify()

    def stop(self) -> None:
        """Ask the recording to end (thread- and signal-safe): pending frames are finished, then it commits."""
        self._stop.set()
        with self._lock:
            self._lock.notify_all()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def close(self) -> None:
        if self.session is not None:
            try:
                self._sub.undeclare()
                self.session.close()
            except Exception:
                pass
            self.session = None

    # ----- decoding (recording thread) -----

    def _ts(self):
        if self._typestore is None:
            from rosbags.typesys import Stores, get_typestore

            self._typestore = get_typestore(Stores.ROS2_HUMBLE)
        return self._typestore

    def _decode(self, stream: str, payload: bytes, encoding: str) -> tuple[str, Decoded] | None:
        """(role, value) of one sample: role 'rgb', 'depth', 'camera_info' or 'state'."""
        last = stream.rsplit("/", 1)[-1]
        st = self.stats[stream]
        if payload[:4] == RAW_MAGIC:
            kind, stamp, arr = decode_raw(payload)
            st.encoding = f"raw {kind}"
            role = "state" if kind == "state" else ("rgb" if kind == "rgb8" else "depth")
            return role, Decoded(stamp, arr)
        schema = encoding.split(";", 1)[1] if ";" in encoding else ""
        msgtype = schema or DEFAULT_TYPES.get(last)
        if msgtype is None:
            raise SourceError(
                f"key {self.key}/{stream}: no ROS type in encoding {encoding!r} and unknown key suffix {last!r}"
            )
        msg = self._ts().deserialize_cdr(payload, msgtype)
        st.encoding = msgtype
        if msgtype.endswith("/CameraInfo"):
            rec = camera_info_record(msg)
            return "camera_info", Decoded(rec.stamp_ns, rec.K)
        if msgtype.endswith("/JointState"):
            rec = joint_state_record(msg)
            return "state", Decoded(rec.stamp_ns, rec.position)
        if msgtype.endswith("/CompressedImage"):
            arr = decode_compressed_image(str(msg.format), msg.data)
        elif msgtype.endswith("/Image"):
            arr = decode_raw_image(
                str(msg.encoding), int(msg.height), int(msg.width), int(msg.step), msg.data, bool(msg.is_bigendian)
            )
        else:
            raise SourceError(f"key {self.key}/{stream}: type {msgtype} not recorded")
        st.encoding += f" {getattr(msg, 'encoding', getattr(msg, 'format', ''))}"
        return ("depth" if arr.ndim == 2 else "rgb"), Decoded(stamp_ns(msg.header.stamp), arr)

    def _drain(self) -> None:
        """Decode every queued sample into the per-stream buffers."""
        with self._lock:
            batches = {s: list(q) for s, q in self._queues.items() if q}
            for q in self._queues.values():
                q.clear()
        for stream, items in batches.items():
            for payload, encoding, arrived in items:
                if self.first_arrival is None:
                    self.first_arrival = arrived
                try:
                    out = self._decode(stream, payload, encoding)
                except Exception as e:
                    self.stats[stream].decode_errors += 1
                    if self.stats[stream].decode_errors == 1:
                        print(f"d4d record: {self.key}/{stream}: cannot decode a sample: {e}", file=sys.stderr)
                    continue
                if out is None:
                    continue
                role, dec = out
                self._store(stream, role, dec, arrived)

    def _store(self, stream: str, role: str, dec: Decoded, arrived: float) -> None:
        cam = stream.rsplit("/", 1)[0] if "/" in stream else stream
        if role == "camera_info":
            self.latest_k[cam] = dec.value
            return
        name = f"{cam}/{role}" if role in ("rgb", "depth") else "state"
        self._roles.setdefault(name, stream)
        if self.layout is not None and name not in self.layout["streams"]:
            self.late_streams.add(stream)
            return
        if role == "rgb" and (self.layout is None or name == self.layout["reference"]):
            self.pending.append((name, dec, arrived))
            if len(self.pending) > self.buffer:
                self.pending.popleft()
                self.stats[stream].dropped_buffer_full += 1
        buf = self.recent.setdefault(name, deque(maxlen=self.buffer))
        buf.append(dec)

    # ----- layout and synchronisation -----

    def _fix_layout(self) -> None:
        names = sorted(self.recent)
        cams = sorted({n.split("/")[0] for n in names if n.endswith("/rgb")})
        ref = f"{cams[0]}/rgb"
        self.layout = {
            "cameras": cams,
            "reference": ref,
            "streams": set(names),
            "stream_keys": {n: f"{self.key}/{self._roles[n]}" for n in names},
        }
        self.pending = deque(p for p in self.pending if p[0] == ref)  # other cameras' images are partners, not frames
        if self.tolerance_s is None:
            t = [d.stamp for d in self.recent[ref]]
            self.tolerance_s = float(np.median(np.diff(t))) / 2e9 if len(t) > 1 else 0.05

    def _nearest(self, name: str, stamp: int) -> Decoded | None:
        buf = self.recent.get(name)
        if not buf:
            return None
        best = min(buf, key=lambda d: abs(d.stamp - stamp))
        return best if abs(best.stamp - stamp) <= self.tolerance_s * 1e9 else None

    def _ready(self, name: str, dec: Decoded, arrived: float, final: bool) -> bool:
        if final or time.monotonic() - arrived > self.latency_s:
            return True
        horizon = dec.stamp + self.tolerance_s * 1e9
        return all(
            self.recent.get(n) and self.recent[n][-1].stamp > horizon
            for n in self.layout["streams"]
            if n != self.layout["reference"]
        )

    def _frame(self, dec: Decoded) -> FrameData | None:
        lay = self.layout
        rgb, depth, K = {}, {}, {}
        for cam in lay["cameras"]:
            name = f"{cam}/rgb"
            d = dec if name == lay["reference"] else self._nearest(name, dec.stamp)
            if d is None:
                self.stats[self._stream_of(name)].unmatched += 1
                return None
            rgb[cam] = d.value
            if f"{cam}/depth" in lay["streams"]:
                dd = self._nearest(f"{cam}/depth", dec.stamp)
                if dd is None:
                    self.stats[self._stream_of(f"{cam}/depth")].unmatched += 1
                    return None
                depth[cam] = dd.value
            K[cam] = self.latest_k.get(cam, self.intrinsics)
        state = None
        if "state" in lay["streams"]:
            s = self._nearest("state", dec.stamp)
            if s is None:
                self.stats[self._stream_of("state")].unmatched += 1
                return None
            state = s.value
        return FrameData(
            timestamp=0.0,
            rgb=rgb,
            depth=depth or None,
            intrinsics=K if any(v is not None for v in K.values()) else None,
            state=state,
        )

    def _stream_of(self, name: str) -> str:
        return self.layout["stream_keys"][name][len(self.key) + 1 :]

    # ----- episodes -----

    def _wait(self, timeout: float) -> None:
        with self._lock:
            if not any(self._queues.values()) and not self._stop.is_set():
                self._lock.wait(timeout)

    def frames(self) -> Iterator[FrameData]:
        """Synchronized frames until stop (or the episode length); timestamps from the episode's first frame."""
        t_first: int | None = None
        while True:
            self._drain()
            final = self._stop.is_set()
            if self.layout is None:
                if (
                    self.recent
                    and any(n.endswith("/rgb") for n in self.recent)
                    and (final or time.monotonic() - self.first_arrival >= self.settle_s)
                ):
                    self._fix_layout()
                elif final:
                    return
                else:
                    self._wait(0.05)
                    continue
            if self._carry is not None:
                self.pending.appendleft(self._carry)
                self._carry = None
            while self.pending and self._ready(*self.pending[0], final):
                name, dec, arrived = self.pending.popleft()
                if self._last_stamp is not None and dec.stamp <= self._last_stamp:
                    self.out_of_order += 1
                    continue
                if t_first is not None and self.episode_seconds and dec.stamp - t_first >= self.episode_seconds * 1e9:
                    self._carry = (name, dec, arrived)
                    return
                frame = self._frame(dec)
                if frame is None:
                    continue
                if t_first is None:
                    t_first = dec.stamp
                frame.timestamp = (dec.stamp - t_first) / 1e9
                self._last_stamp = dec.stamp
                self.frames_emitted += 1
                yield frame
            if final and not self.pending:
                return
            self._wait(0.05)

    def episodes(self) -> Iterator[EpisodeData]:
        """One episode per recording, or one per `episode_seconds`; ends when stopped."""
        i = 0
        while True:
            started = datetime.now(timezone.utc).isoformat(timespec="seconds")
            frames = self.frames()
            first = next(frames, None)
            if first is None:
                return
            lay = self.layout

            meta: dict[str, Any] = {}

            def chain(first=first, frames=frames, meta=meta):
                yield first
                yield from frames
                meta["recording"] = self.report()  # the writer reads meta after the last frame

            cams = lay["cameras"]
            meta.update(
                {
                    "converter": CONVERTER,
                    "keyexpr": self.key,
                    "cameras": {
                        c: {
                            "image_key": lay["stream_keys"].get(f"{c}/rgb"),
                            "depth_key": lay["stream_keys"].get(f"{c}/depth"),
                            "intrinsics_from": "camera_info"
                            if c in self.latest_k
                            else ("--intrinsics" if self.intrinsics is not None else None),
                        }
                        for c in cams
                    },
                    "state_key": lay["stream_keys"].get("state"),
                }
            )
            yield EpisodeData(
                name=f"{self.key.replace('/', '_')}-{started}-{i}",
                cameras=cams,
                frames=chain(),
                fps=self._fps(),
                source="zenoh",
                source_uri=f"zenoh/{self.key}#start={started}&episode={i}",
                source_checksum=hashlib.sha256(f"zenoh/{self.key}/{started}/{i}/{time.time_ns()}".encode()).hexdigest(),
                embodiment="robot",
                meta=meta,
            )
            i += 1
            if self._stop.is_set() and not self.pending and self._carry is None:
                return

    def _fps(self) -> float:
        t = [d.stamp for d in self.recent.get(self.layout["reference"], ())]
        return round(1e9 / float(np.median(np.diff(t))), 6) if len(t) > 1 else 0.0

    def report(self) -> dict[str, Any]:
        """Counts per key: received, dropped (buffer full), decode errors, unmatched at sync."""
        return {
            "keyexpr": self.key,
            "frames": self.frames_emitted,
            "tolerance_s": self.tolerance_s,
            "streams": {s: vars(v) for s, v in sorted(self.stats.items())},
            "late_streams_ignored": sorted(self.late_streams),
            "out_of_order": self.out_of_order,
        }


def format_report(rep: dict[str, Any]) -> str:
    parts = [
        f"{s}: {v['received']} received, {v['dropped_buffer_full']} dropped (buffer full), {v['unmatched']} unmatched"
        + (f", {v['decode_errors']} undecodable" if v["decode_errors"] else "")
        for s, v in rep["streams"].items()
    ]
    return f"{rep['frames']} frames; " + "; ".join(parts)


# ----- test publisher ----------------------------------------------------------------------


def publish(
    key: str,
    config: Any,
    frames: int,
    fps: float,
    width: int,
    height: int,
    seed: int,
    fmt: str,
    cameras: int = 1,
    wait_s: float = 1.0,
    loop: int = 1,
) -> int:
    """Publish rendered tabletop frames (image, depth, camera_info, joint_states) under `key`; returns frames sent."""
    import zenoh

    from datasets4d.sources.ros.messages import MessageBuilder
    from datasets4d.sources.ros.rosbag import TABLETOP_JOINTS
    from datasets4d.sources.synthetic.tabletop import render_episode

    rendered = [
        list(render_episode(seed + c, num_frames=frames, width=width, height=height, fps=fps).frames)
        for c in range(cameras)
    ]
    from rosbags.typesys import Stores, get_typestore

    mb = MessageBuilder(get_typestore(Stores.ROS2_HUMBLE))
    session = zenoh.open(config)
    pubs: dict[str, Any] = {}

    def put(k: str, payload: bytes, msgtype: str | None) -> None:
        enc = (
            zenoh.Encoding.APPLICATION_CDR.with_schema(msgtype) if msgtype else zenoh.Encoding.APPLICATION_OCTET_STREAM
        )
        pubs[k].put(payload, encoding=enc)

    # declare every publisher first, then give subscribers time to match them
    per_camera = ("image", "depth", "camera_info") if fmt == "cdr" else ("image", "depth")
    for k in [f"cam{c}/{k}" for c in range(cameras) for k in per_camera] + ["joint_states"]:
        pubs[k] = session.declare_publisher(
            f"{key}/{k}", congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
        )
    time.sleep(wait_s)
    print(f"publishing {frames * loop} frames on {key}/**", file=sys.stderr, flush=True)
    period = 1.0 / fps
    t0 = time.time_ns()
    start = time.monotonic()
    sent = 0
    for n in range(frames * loop):
        i = n % frames
        stamp = t0 + int(n * period * 1e9)
        for c in range(cameras):
            f = rendered[c][i]
            cam = f"cam{c}"
            if fmt == "cdr":
                put(
                    f"{cam}/image",
                    mb.serialize(mb.image(f.rgb, "rgb8", stamp, f"{cam}_optical_frame")),
                    "sensor_msgs/msg/Image",
                )
                put(
                    f"{cam}/depth",
                    mb.serialize(mb.image(f.depth, "32FC1", stamp, f"{cam}_optical_frame")),
                    "sensor_msgs/msg/Image",
                )
                put(
                    f"{cam}/camera_info",
                    mb.serialize(mb.camera_info(f.intrinsics, width, height, stamp, f"{cam}_optical_frame")),
                    "sensor_msgs/msg/CameraInfo",
                )
            else:
                put(f"{cam}/image", encode_raw("rgb8", f.rgb, stamp), None)
                put(f"{cam}/depth", encode_raw("16UC1", f.depth, stamp), None)
        f = rendered[0][i]
        if fmt == "cdr":
            put(
                "joint_states",
                mb.serialize(mb.joint_state(TABLETOP_JOINTS, f.state, stamp)),
                "sensor_msgs/msg/JointState",
            )
        else:
            put("joint_states", encode_raw("state", f.state, stamp), None)
        sent += 1
        delay = start + (n + 1) * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    time.sleep(0.5)  # let the last samples leave before closing
    session.close()
    return sent


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m datasets4d.sources.zenoh.recorder",
        description="zenoh test publisher of rendered tabletop frames",
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("publish")
    s.add_argument("--key", required=True)
    s.add_argument("--connect", action="append")
    s.add_argument("--listen", action="append")
    s.add_argument("--frames", type=int, default=8)
    s.add_argument("--loop", type=int, default=1, help="send the frames this many times")
    s.add_argument("--fps", type=float, default=10.0)
    s.add_argument("--size", default="64x48")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--cameras", type=int, default=1)
    s.add_argument("--format", choices=["cdr", "raw"], default="cdr")
    s.add_argument("--wait", type=float, default=1.0)
    a = p.parse_args(argv)
    w, h = (int(x) for x in a.size.split("x"))
    n = publish(
        a.key, zenoh_config(a.connect, a.listen), a.frames, a.fps, w, h, a.seed, a.format, a.cameras, a.wait, a.loop
    )
    print(f"published {n} frames", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
