"""MCAP files through the mcap library: ROS 2 (CDR) channels via mcap-ros2-support, and the
Foxglove schemas (RawImage, CompressedImage, CameraCalibration, FrameTransform(s),
PoseInFrame) in JSON encoding — or protobuf when the `protobuf` package is installed.

One episode per file, assembled exactly as for ROS bags (datasets4d.sources.rosbag: two
passes, nearest-timestamp sync on the first camera, poses through tf); same options.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from datasets4d.errors import SourceError
from datasets4d.format.records import EpisodeData
from datasets4d.sources.base import Source, in_background
from datasets4d.sources.ros.messages import (
    COLOUR_ENCODINGS,
    DEPTH_ENCODINGS,
    CameraInfoRecord,
    ImageRecord,
    TransformRecord,
    UnsupportedEncoding,
    clean_frame,
    decode_compressed_image,
    decode_raw_image,
    is_depth_encoding,
    quat_to_matrix,
    role_of,
)
from datasets4d.sources.ros.rosbag import MessageLog, Trajectory, build_episode, file_checksum, trajectory_from_log

FOXGLOVE_ROLES = {
    "foxglove.RawImage": "image",
    "foxglove.CompressedImage": "image",
    "foxglove.CameraCalibration": "camera_info",
    "foxglove.FrameTransform": "tf",
    "foxglove.FrameTransforms": "tf",
    "foxglove.PoseInFrame": "pose",
}


class JsonDecoderFactory:
    """mcap decoder factory for `json` channels (Foxglove's JSON schemas): bytes -> dict."""

    def decoder_for(self, message_encoding: str, schema: Any) -> Callable[[bytes], Any] | None:
        return json.loads if message_encoding == "json" else None


def _decoder_factories() -> list:
    from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

    factories: list = [Ros2DecoderFactory(), JsonDecoderFactory()]
    try:  # protobuf channels only when the optional packages are there
        from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory

        factories.append(ProtobufDecoderFactory())
    except ImportError:
        pass
    return factories


# ----- Foxglove messages (JSON dicts or protobuf objects) -> records ----------------------


def _get(msg: Any, key: str, default: Any = None) -> Any:
    if isinstance(msg, dict):
        return msg.get(key, default)
    return getattr(msg, key, default)


def _fox_stamp(msg: Any) -> int:
    ts = _get(msg, "timestamp")
    if ts is None:
        return 0
    if hasattr(ts, "ToNanoseconds"):  # google.protobuf.Timestamp
        return int(ts.ToNanoseconds())
    return int(_get(ts, "sec", 0)) * 1_000_000_000 + int(_get(ts, "nsec", _get(ts, "nanosec", 0)))


def _fox_bytes(data: Any) -> bytes:
    if isinstance(data, str):  # JSON encodes bytes fields as base64
        return base64.b64decode(data)
    return bytes(data)


def _fox_vec(v: Any, keys: str) -> list[float]:
    return [float(_get(v, k, 0.0)) for k in keys]


def _fox_rigid(translation: Any, rotation: Any) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(*_fox_vec(rotation, "xyzw")) if rotation is not None else np.eye(3)
    T[:3, 3] = _fox_vec(translation, "xyz") if translation is not None else 0.0
    return T


def foxglove_record(schema: str, msg: Any) -> Any:
    """Records of a Foxglove-schema message (same records as ROS messages give)."""
    if schema == "foxglove.RawImage":
        enc, h, w, step = (
            str(_get(msg, "encoding")),
            int(_get(msg, "height")),
            int(_get(msg, "width")),
            int(_get(msg, "step", 0)),
        )
        data = _fox_bytes(_get(msg, "data", b""))
        if enc.lower() not in COLOUR_ENCODINGS + DEPTH_ENCODINGS:
            raise UnsupportedEncoding(
                f"pixel encoding {enc!r} is not supported (supported: {', '.join(COLOUR_ENCODINGS + DEPTH_ENCODINGS)})"
            )
        return ImageRecord(
            _fox_stamp(msg),
            clean_frame(str(_get(msg, "frame_id", ""))),
            is_depth_encoding(enc),
            enc,
            lambda: decode_raw_image(enc, h, w, step, data),
        )
    if schema == "foxglove.CompressedImage":
        fmt = str(_get(msg, "format", ""))
        data = _fox_bytes(_get(msg, "data", b""))
        return ImageRecord(
            _fox_stamp(msg),
            clean_frame(str(_get(msg, "frame_id", ""))),
            is_depth_encoding(fmt),
            fmt,
            lambda: decode_compressed_image(fmt, data),
        )
    if schema == "foxglove.CameraCalibration":
        K = np.asarray(list(_get(msg, "K")), np.float64).reshape(3, 3)
        return CameraInfoRecord(
            _fox_stamp(msg),
            clean_frame(str(_get(msg, "frame_id", ""))),
            K,
            int(_get(msg, "width", 0)),
            int(_get(msg, "height", 0)),
            str(_get(msg, "distortion_model", "")),
            [float(x) for x in _get(msg, "D", [])],
        )
    if schema == "foxglove.FrameTransform":
        return [_fox_transform(msg)]
    if schema == "foxglove.FrameTransforms":
        return [_fox_transform(t) for t in _get(msg, "transforms", [])]
    if schema == "foxglove.PoseInFrame":
        pose = _get(msg, "pose")
        return TransformRecord(
            _fox_stamp(msg),
            clean_frame(str(_get(msg, "frame_id", ""))),
            "",
            _fox_rigid(_get(pose, "position"), _get(pose, "orientation")),
        )
    raise SourceError(f"schema {schema} is not supported")


def _fox_transform(msg: Any) -> TransformRecord:
    return TransformRecord(
        _fox_stamp(msg),
        clean_frame(str(_get(msg, "parent_frame_id", ""))),
        clean_frame(str(_get(msg, "child_frame_id", ""))),
        _fox_rigid(_get(msg, "translation"), _get(msg, "rotation")),
    )


# ----- the log -----------------------------------------------------------------------------


class McapLog(MessageLog):
    """An MCAP file read with mcap's own reader; ROS 2 and Foxglove schemas become records."""

    storage = "mcap"
    _last_time: int | None = None  # log time of the last message read (locates damage)

    def __init__(self, path: str) -> None:
        from mcap.reader import make_reader

        self.path = path
        try:
            self._file = open(path, "rb")
            self.reader = make_reader(self._file)
            self.summary = self.reader.get_summary()
        except Exception as e:
            raise SourceError(f"{path}: cannot open MCAP file: {type(e).__name__}: {e}") from None
        if self.summary is None:
            raise SourceError(f"{path}: MCAP file has no summary (truncated or still being written?)")
        self._factories = _decoder_factories()
        self._decoders: dict[int, Callable[[bytes], Any] | None] = {}
        schemas = self.summary.schemas
        self._types = {
            ch.topic: (schemas[ch.schema_id].name if ch.schema_id in schemas else "")
            for ch in self.summary.channels.values()
        }
        self._channels = {ch.id: ch for ch in self.summary.channels.values()}
        stats = self.summary.statistics
        self.start_ns = int(stats.message_start_time) if stats else 0
        self._encodings = {ch.topic: ch.message_encoding for ch in self.summary.channels.values()}

    def topics(self) -> dict[str, str]:
        return dict(self._types)

    def message_counts(self) -> dict[str, int]:
        stats = self.summary.statistics
        out: dict[str, int] = {}
        for cid, n in (stats.channel_message_counts if stats else {}).items():
            out[self._channels[cid].topic] = out.get(self._channels[cid].topic, 0) + n
        return out

    def role(self, msgtype: str) -> str:
        return FOXGLOVE_ROLES.get(msgtype) or role_of(msgtype)

    def record(self, topic: str, msgtype: str, msg: Any) -> Any:
        if msgtype.startswith("foxglove."):
            return foxglove_record(msgtype, msg)
        return super().record(topic, msgtype, msg)

    def _decoder(self, schema: Any, channel: Any) -> Callable[[bytes], Any]:
        if channel.id not in self._decoders:
            dec = None
            for f in self._factories:
                dec = f.decoder_for(channel.message_encoding, schema)
                if dec is not None:
                    break
            self._decoders[channel.id] = dec
        dec = self._decoders[channel.id]
        if dec is None:
            raise SourceError(
                f"topic {channel.topic}: no decoder for {channel.message_encoding!r} messages of schema "
                f"{schema.name if schema else '?'} (protobuf needs the mcap-protobuf-support package)"
            )
        return dec

    def _iter_raw(self, topics: set[str]) -> Iterator[tuple[str, int, Any]]:
        if not topics:
            return
        for schema, channel, message in self.reader.iter_messages(topics=sorted(topics), log_time_order=True):
            dec = self._decoder(schema, channel)
            yield channel.topic, int(message.log_time), (lambda data=message.data, dec=dec: dec(data))
            self._last_time = int(message.log_time)

    def damage_hint(self) -> str:
        # the first chunk not yet fully read when iteration failed
        idx = sorted(self.summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        for ci in idx:
            if self._last_time is None or ci.message_end_time > self._last_time:
                return f", in the chunk at byte {ci.chunk_start_offset}"
        return ""

    def close(self) -> None:
        try:
            self._file.close()
        except Exception:
            pass


def read_trajectory(
    path: str, topic: str | None = None, parent: str | None = None, child: str | None = None
) -> Trajectory:
    """An MCAP file's trajectory: of a pose topic, or of the tf chain parent <- child."""
    return trajectory_from_log(McapLog(path), topic, parent, child)


class McapSource(Source):
    """.mcap files: ROS 2 CDR channels and Foxglove JSON/protobuf schemas; one episode per file."""

    kind = "mcap"
    description = "MCAP files: ROS 2 (CDR) and Foxglove (JSON/protobuf) images, calibration, transforms"

    @classmethod
    def can_read(cls, uri: str) -> bool:
        p = Path(uri)
        # an .mcap inside a ROS 2 bag folder (metadata.yaml) is the rosbag source's
        return p.is_file() and p.suffix == ".mcap" and not (p.parent / "metadata.yaml").exists()

    def checksum(self) -> str:
        return file_checksum(self.uri)

    def episodes(self) -> Iterator[EpisodeData]:
        if not Path(self.uri).is_file():
            raise SourceError(f"{self.uri}: no such file")
        checksum = in_background(file_checksum, self.uri)
        yield build_episode(McapLog(self.uri), self.kind, self.uri, checksum, self.options)
