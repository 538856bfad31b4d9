"""The records sources yield and the writer stores: frames, episodes, source-delivered annotations."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np


@dataclass
class FrameData:
    """One synchronized time step of an episode: per-camera images plus robot vectors.

    rgb: camera -> HxWx3 uint8; depth: camera -> HxW float32 metres (0 = invalid);
    intrinsics: camera -> 3x3; pose: camera -> 4x4 camera-to-world;
    annotations: annotation name -> camera -> {column: array} (e.g. ground-truth flow).
    """

    timestamp: float
    rgb: dict[str, np.ndarray]
    depth: dict[str, np.ndarray] | None = None
    intrinsics: dict[str, np.ndarray] | None = None
    pose: dict[str, np.ndarray] | None = None
    state: np.ndarray | None = None
    action: np.ndarray | None = None
    annotations: dict[str, dict[str, dict[str, np.ndarray]]] | None = None


@dataclass
class AnnotationSpec:
    """An annotation a source delivers with its frames (e.g. a simulator's exact flow)."""

    kind: str
    columns: dict[str, dict]  # column -> codec spec
    provenance: dict[str, Any] = field(default_factory=dict)


@dataclass
class EpisodeData:
    """An episode as a source yields it; `frames` may be a lazy iterator (bounded memory)."""

    name: str
    cameras: list[str]
    frames: Iterable[FrameData]
    fps: float
    source: str
    source_uri: str
    source_checksum: str = ""
    embodiment: str = "robot"
    robot_type: str = ""
    task: str = ""
    meta: dict[str, Any] = field(default_factory=dict)
    annotations: dict[str, AnnotationSpec] = field(default_factory=dict)
