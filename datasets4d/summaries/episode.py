"""The per-episode summary the writer computes at ingest, stored as JSON in ``episodes.summary`` (FORMAT.md).

Frame count, state/action moments and quantile sketches, depth range/validity/sketch, RGB
channel histograms per camera, and summaries of the annotations a source delivers with its
frames (e.g. the synthetic ``flow.gt``). Everything is mergeable across episodes, so
``d4d stats`` combines summaries and never averages per-episode quantiles.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from datasets4d.format.records import FrameData
from datasets4d.summaries.annotation import AnnotationSummary, annotation_kind
from datasets4d.summaries.kinds import ChannelHistogram, DepthSummary
from datasets4d.summaries.vectors import VectorSummary


class EpisodeSummary:
    """Accumulates an episode's frames into a small JSON-able summary (see the module docstring).

    `add(frame, depth)` receives the first camera's depth; RGB and source-delivered
    annotations are summarised for every camera the frame carries.
    """

    def __init__(self) -> None:
        self.frames = 0
        self.state = VectorSummary()
        self.action = VectorSummary()
        self.depth = DepthSummary()
        self.rgb: dict[str, ChannelHistogram] = {}
        self.annotations: dict[str, AnnotationSummary] = {}

    def add(self, frame: FrameData, depth: np.ndarray | None) -> None:
        """Fold in one frame: its state/action vectors, depth map, images and annotations."""
        self.frames += 1
        if frame.state is not None:
            self.state.add(frame.state)
        if frame.action is not None:
            self.action.add(frame.action)
        if depth is not None:
            self.depth.add(depth)
        for cam, img in (frame.rgb or {}).items():
            if img is not None:
                self.rgb.setdefault(cam, ChannelHistogram()).add(img)
        for name, per_cam in (frame.annotations or {}).items():
            acc = self.annotations.setdefault(name, AnnotationSummary(annotation_kind(name)))
            for cols in per_cam.values():
                acc.add(cols)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary; depth, rgb and annotations appear only when the episode had them."""
        out: dict[str, Any] = {"frames": self.frames, "state": self.state.to_dict(), "action": self.action.to_dict()}
        if self.depth.pixels:
            out["depth"] = self.depth.to_dict()
        if self.rgb:
            out["rgb"] = {cam: h.to_dict() for cam, h in self.rgb.items()}
        if self.annotations:
            out["annotations"] = {name: a.to_dict() for name, a in self.annotations.items()}
        return out
