"""The rosbag and mcap sources: one episode per bag or MCAP file.

rosbag: ROS 1 `.bag` files and ROS 2 bag folders (sqlite3 or mcap storage) through rosbags' AnyReader.
mcap: `.mcap` files through mcap's reader (ROS 2 CDR channels and the Foxglove schemas). Both assemble
episodes the same way (``episode``: two passes, nearest-timestamp sync on the first camera, poses
through tf) and read the same options (``options.OPTIONS``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator

from datasets4d.errors import SourceError
from datasets4d.format.records import EpisodeData
from datasets4d.sources.base import Source, in_background
from datasets4d.sources.ros.bag import RosbagLog
from datasets4d.sources.ros.episode import build_episode
from datasets4d.sources.ros.mcap import McapLog
from datasets4d.sources.ros.options import OPTIONS
from datasets4d.util.hashing import tree_sha256


def log_checksum(path: str) -> str:
    """sha256 of a log file, or of every file of a bag folder (names and bytes, in name order)."""
    try:
        os.stat(path)  # a missing path is an error, not the checksum of an empty folder
        return tree_sha256(path)
    except OSError as e:
        raise SourceError(f"{e.filename or path}: cannot read: {e.strerror or e}") from None


class RosbagSource(Source):
    """ROS 1 .bag files and ROS 2 bag folders (sqlite3, mcap) through rosbags: one episode per bag."""

    kind = "rosbag"
    description = "ROS 1 .bag and ROS 2 bags (sqlite3/mcap): images, depth, CameraInfo, JointState, tf, poses"
    OPTIONS = OPTIONS

    @classmethod
    def can_read(cls, uri: str) -> bool:
        """A .bag file, a ROS 2 bag folder (metadata.yaml), or a .db3/.mcap inside one."""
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
        """sha256 of the bag file or of the bag folder's files."""
        return log_checksum(self._path())

    def episodes(self) -> Iterator[EpisodeData]:
        """The bag's one episode (checksummed on another thread while the bag is scanned)."""
        path = self._path()
        checksum = in_background(log_checksum, path)
        yield build_episode(RosbagLog(path), self.kind, path, checksum, self.options)


class McapSource(Source):
    """.mcap files: ROS 2 CDR channels and Foxglove JSON/protobuf schemas; one episode per file."""

    kind = "mcap"
    description = "MCAP files: ROS 2 (CDR) and Foxglove (JSON/protobuf) images, calibration, transforms"
    OPTIONS = OPTIONS

    @classmethod
    def can_read(cls, uri: str) -> bool:
        """An .mcap file that is not inside a ROS 2 bag folder."""
        p = Path(uri)
        # an .mcap inside a ROS 2 bag folder (metadata.yaml) is the rosbag source's
        return p.is_file() and p.suffix == ".mcap" and not (p.parent / "metadata.yaml").exists()

    def checksum(self) -> str:
        """sha256 of the file."""
        return log_checksum(self.uri)

    def episodes(self) -> Iterator[EpisodeData]:
        """The file's one episode (checksummed on another thread while the file is scanned)."""
        if not Path(self.uri).is_file():
            raise SourceError(f"{self.uri}: no such file")
        checksum = in_background(log_checksum, self.uri)
        yield build_episode(McapLog(self.uri), self.kind, self.uri, checksum, self.options)
