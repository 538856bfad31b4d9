"""The mcap backend: MCAP files through the mcap library.

ROS 2 (CDR) channels decode via mcap-ros2-support, and the Foxglove schemas (``foxglove``) in JSON
encoding — or protobuf when the `protobuf` package is installed.
"""

from __future__ import annotations

import json
from typing import Any, Callable, Iterator

from datasets4d.errors import SourceError
from datasets4d.sources.ros.foxglove import FOXGLOVE_ROLES, foxglove_record
from datasets4d.sources.ros.msgtypes import role_of
from datasets4d.sources.ros.records import ros_record


class JsonDecoderFactory:
    """mcap decoder factory for `json` channels (Foxglove's JSON schemas): bytes -> dict."""

    def decoder_for(self, message_encoding: str, schema: Any) -> Callable[[bytes], Any] | None:
        """json.loads for `json` channels, else None."""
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


class McapLog:
    """An MCAP file read with mcap's own reader; ROS 2 and Foxglove schemas become records (a ``MessageLog``)."""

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

    def topics(self) -> dict[str, str]:
        """Topic -> schema name (ROS 2 type or Foxglove schema)."""
        return dict(self._types)

    def message_counts(self) -> dict[str, int]:
        """Topic -> number of messages, from the file's statistics."""
        stats = self.summary.statistics
        out: dict[str, int] = {}
        for cid, n in (stats.channel_message_counts if stats else {}).items():
            out[self._channels[cid].topic] = out.get(self._channels[cid].topic, 0) + n
        return out

    def role(self, msgtype: str) -> str:
        """The role of a Foxglove schema or a ROS message type."""
        return FOXGLOVE_ROLES.get(msgtype) or role_of(msgtype)

    def record(self, msgtype: str, msg: Any) -> Any:
        """What a decoded Foxglove or ROS message becomes: its records."""
        if msgtype.startswith("foxglove."):
            return foxglove_record(msgtype, msg)
        return ros_record(msgtype, msg)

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

    def raw_messages(self, topics: set[str]) -> Iterator[tuple[str, int, Callable[[], Any]]]:
        """(topic, log time ns, decode) in log-time order."""
        if not topics:
            return
        for schema, channel, message in self.reader.iter_messages(topics=sorted(topics), log_time_order=True):
            dec = self._decoder(schema, channel)
            yield channel.topic, int(message.log_time), (lambda data=message.data, dec=dec: dec(data))
            self._last_time = int(message.log_time)

    def damage_hint(self) -> str:
        """The first chunk not yet fully read when iteration failed."""
        idx = sorted(self.summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        for ci in idx:
            if self._last_time is None or ci.message_end_time > self._last_time:
                return f", in the chunk at byte {ci.chunk_start_offset}"
        return ""

    def close(self) -> None:
        """Close the file (errors ignored)."""
        try:
            self._file.close()
        except Exception:
            pass
