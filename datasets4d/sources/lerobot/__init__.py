"""LeRobot dataset roots (v2.x, v3.0): the metadata and the source."""

from datasets4d.sources.lerobot.source import LeRobotSource

__all__ = ["LeRobotSource"]
