"""Message logs (ROS bags, MCAP files): what a backend provides, and reading messages with located errors.

Errors name the file, the topic and the message (or the damaged chunk).

Two backends implement :class:`MessageLog`: ``bag.RosbagLog`` (rosbags' AnyReader) and
``mcap.McapLog`` (mcap's own reader, with the Foxglove schemas).
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any, Callable, Iterator, Protocol

import numpy as np

from datasets4d.errors import SourceError
from datasets4d.sources.ros.records import ImageRecord


class MessageLog(Protocol):
    """A recorded message log: topics with their types, messages in log order, and their deserialisation."""

    path: str
    storage: str
    start_ns: int  # log time of the first message (error messages give offsets from it)

    def topics(self) -> dict[str, str]:
        """Topic -> message type (ROS 2 spelling, or the schema name)."""

    def message_counts(self) -> dict[str, int]:
        """Topic -> number of messages, as the log's index says."""

    def role(self, msgtype: str) -> str:
        """What a type is used for: image, camera_info, joint_state, tf, pose or other."""

    def record(self, msgtype: str, msg: Any) -> Any:
        """What one deserialised message becomes: a record, a list of records, or the message itself."""

    def raw_messages(self, topics: set[str]) -> Iterator[tuple[str, int, Callable[[], Any]]]:
        """(topic, log time ns, deserialise) of the topics' messages, in log order."""

    def damage_hint(self) -> str:
        """Where the damage is, when the format can tell (e.g. ", in the chunk at byte N"), else ""."""

    def close(self) -> None:
        """Release the file."""


def message_position(log: MessageLog, topic: str, index: int, log_ns: int) -> str:
    """Where a message is, for error messages: "topic T message I (log time +S s)"."""
    return f"topic {topic} message {index} (log time +{(log_ns - log.start_ns) / 1e9:.3f} s)"


def read_messages(log: MessageLog, topics: set[str]) -> Iterator[tuple[str, int, int, Any]]:
    """(topic, index within topic, log time ns, record) in log order; errors name file, topic, offset."""
    counts: dict[str, int] = defaultdict(int)
    types = log.topics()
    last = "the start"
    it = log.raw_messages(topics)
    while True:
        try:
            topic, log_ns, deserialise = next(it)
        except StopIteration:
            return
        except SourceError:
            raise
        except Exception as e:  # corrupt chunk, truncated file, CRC mismatch, ...
            raise SourceError(
                f"{log.path}: damaged data after {last}{log.damage_hint()}: {type(e).__name__}: {e}"
            ) from None
        i = counts[topic]
        counts[topic] += 1
        where = message_position(log, topic, i, log_ns)
        try:
            rec = log.record(types[topic], deserialise())
        except SourceError as e:
            raise type(e)(f"{log.path}: {where}: {e}") from None
        except Exception as e:
            raise SourceError(f"{log.path}: {where}: cannot decode {types[topic]}: {type(e).__name__}: {e}") from None
        last = where
        yield topic, i, log_ns, rec


def decode_image(log: MessageLog, topic: str, index: int, log_ns: int, rec: ImageRecord) -> np.ndarray:
    """The pixels of an image record; errors name the file, topic and message."""
    try:
        return rec.decode()
    except SourceError as e:
        raise type(e)(f"{log.path}: {message_position(log, topic, index, log_ns)}: {e}") from None
    except Exception as e:
        raise SourceError(
            f"{log.path}: {message_position(log, topic, index, log_ns)}: cannot decode image: {type(e).__name__}: {e}"
        ) from None
