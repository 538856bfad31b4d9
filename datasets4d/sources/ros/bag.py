"""The rosbags backend: ROS 1 `.bag` files and ROS 2 bag folders (sqlite3 or mcap storage) through AnyReader."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any, Callable, Iterator

from datasets4d.errors import SourceError
from datasets4d.sources.ros.msgtypes import normalise_msgtype, role_of
from datasets4d.sources.ros.records import ros_record


class RosbagLog:
    """A ROS 1 bag or ROS 2 bag folder (sqlite3 / mcap) read with rosbags' AnyReader (a ``MessageLog``)."""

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
        """Topic -> message type (ROS 2 spelling)."""
        return dict(self._types)

    def message_counts(self) -> dict[str, int]:
        """Topic -> number of messages over the bag's connections."""
        out: dict[str, int] = defaultdict(int)
        for c in self.reader.connections:
            out[c.topic] += c.msgcount
        return dict(out)

    def role(self, msgtype: str) -> str:
        """The role of a ROS message type."""
        return role_of(msgtype)

    def record(self, msgtype: str, msg: Any) -> Any:
        """What a deserialised ROS message becomes: its records (see ``records.ros_record``)."""
        return ros_record(msgtype, msg)

    def raw_messages(self, topics: set[str]) -> Iterator[tuple[str, int, Callable[[], Any]]]:
        """(topic, log time ns, deserialise) in log order."""
        conns = [c for c in self.reader.connections if c.topic in topics]
        if not conns:
            return
        for conn, t, raw in self.reader.messages(connections=conns):
            yield conn.topic, t, (lambda raw=raw, conn=conn: self.reader.deserialize(raw, conn.msgtype))

    def damage_hint(self) -> str:
        """The first ROS 1 chunk that does not decompress, with its topics."""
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
        """Close the reader (errors ignored)."""
        try:
            self.reader.close()
        except Exception:
            pass


def _ros2_storage(path: str) -> str:
    p = Path(path)
    if p.is_dir():
        return "mcap" if any(f.suffix == ".mcap" for f in p.iterdir()) else "sqlite3"
    return "mcap" if p.suffix == ".mcap" else "sqlite3"
