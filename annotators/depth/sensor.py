"""Sensor depth pass-through: the frames' depth in metres, with holes, out-of-range and flying pixels set to 0."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from annotators.base import Annotator, EpisodeContext, SkipEpisode
from annotators.depth import DEPTH_OUT


class SensorDepth(Annotator):
    """The frames' sensor depth, in metres, with holes (invalid, out of range, flying pixels) set to 0."""

    name: ClassVar[str] = "depth.sensor"
    kind: ClassVar[str] = "depth"
    version: ClassVar[str] = "1.0"
    description: ClassVar[str] = "sensor depth pass-through with hole masks and unit scaling"
    model_id: ClassVar[str] = "sensor"
    frame_inputs: ClassVar[tuple[str, ...]] = ("depth",)
    outputs: ClassVar[dict[str, dict]] = DEPTH_OUT
    # scale: multiplies the stored values (e.g. 0.001 for a source that stored millimetres as metres);
    # edge_jump: relative depth jump to a neighbour above which a pixel is a flying pixel (0 = off)
    params: ClassVar[dict[str, Any]] = {"scale": 1.0, "min_depth": 0.0, "max_depth": 65.0, "edge_jump": 0.0}
    batch_size: ClassVar[int] = 32

    def check_dataset(self, episodes: list[dict[str, Any]]) -> None:
        """Skip the dataset when no episode has sensor depth."""
        if not any(e.get("has_depth") for e in episodes):
            raise SkipEpisode("no episode has sensor depth in its frames")

    def check_episode(self, episode: dict[str, Any], covered: dict[str, set[int]]) -> None:
        """Skip an episode without sensor depth."""
        if not episode.get("has_depth"):
            raise SkipEpisode(f"episode {episode['episode']} has no sensor depth")

    def process(self, batch: dict[str, np.ndarray], ctx: EpisodeContext) -> dict[str, np.ndarray]:
        """The cleaned depth of every frame."""
        return {"depth": np.stack([self.clean(d) for d in batch["depth"]])}

    def clean(self, depth: np.ndarray) -> np.ndarray:
        """Scaled depth with every doubtful pixel set to 0."""
        d = np.asarray(depth, np.float32) * np.float32(self.p["scale"])
        bad = ~np.isfinite(d) | (d <= 0) | (d < self.p["min_depth"]) | (d > self.p["max_depth"])
        if self.p["edge_jump"] > 0:
            pad = np.pad(np.where(bad, 0, d), 1, mode="edge")
            for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
                n = pad[dy : dy + d.shape[0], dx : dx + d.shape[1]]
                bad |= (n > 0) & (np.abs(n - d) > self.p["edge_jump"] * np.minimum(n, d))
        return np.where(bad, 0, d).astype(np.float32)
