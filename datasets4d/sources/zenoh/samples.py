"""Decoding one zenoh sample: a raw frame, or a CDR ROS message typed by the encoding's schema or the key.

A CDR payload's ROS type comes from the sample's encoding schema
(`application/cdr;sensor_msgs/msg/Image`) or, without one, from the key's last segment.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from datasets4d.errors import SourceError
from datasets4d.sources.ros.images import decode_compressed_image, decode_raw_image
from datasets4d.sources.ros.msgtypes import stamp_ns
from datasets4d.sources.ros.records import camera_info_record, joint_state_record
from datasets4d.sources.zenoh.raw import RAW_MAGIC, decode_raw

#: CDR type by the key's last segment, when the sample's encoding names no schema.
DEFAULT_TYPES = {
    "image": "sensor_msgs/msg/Image",
    "depth": "sensor_msgs/msg/Image",
    "compressed": "sensor_msgs/msg/CompressedImage",
    "camera_info": "sensor_msgs/msg/CameraInfo",
    "joint_states": "sensor_msgs/msg/JointState",
}


@dataclass
class StreamStats:
    """Counts of one key: received, dropped (buffer full), undecodable, unmatched at sync; its encoding."""

    received: int = 0
    dropped_buffer_full: int = 0
    decode_errors: int = 0
    unmatched: int = 0  # reference frames dropped because this stream had nothing near
    encoding: str = ""


@dataclass
class Decoded:
    """A decoded sample: its stamp (ns) and value."""

    stamp: int
    value: Any  # RGB uint8 / depth float32 / state float32 / K 3x3


class SampleDecoder:
    """Decodes the samples under one key expression (CDR through a ROS 2 rosbags typestore)."""

    def __init__(self, key: str) -> None:
        self.key = key
        self._typestore = None

    def _ts(self) -> Any:
        if self._typestore is None:
            from rosbags.typesys import Stores, get_typestore

            self._typestore = get_typestore(Stores.ROS2_HUMBLE)
        return self._typestore

    def decode(self, stream: str, payload: bytes, encoding: str, st: StreamStats) -> tuple[str, Decoded]:
        """(role, value) of one sample: role 'rgb', 'depth', 'camera_info' or 'state'; notes the encoding in `st`."""
        last = stream.rsplit("/", 1)[-1]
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
