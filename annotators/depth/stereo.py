"""Stereo depth: OpenCV semi-global block matching on rectified pairs, Z = baseline * f / (d + doffs)."""

from __future__ import annotations

import json
from typing import Any, ClassVar

import cv2
import numpy as np

from annotators.base import Annotator, AnnotatorError, EpisodeContext, SkipEpisode
from annotators.depth import DEPTH_OUT


def sgbm_disparity(
    left: np.ndarray,
    right: np.ndarray,
    num_disparities: int = 128,
    block_size: int = 5,
    uniqueness: int = 10,
    speckle_window: int = 100,
    speckle_range: int = 2,
    disp12_max_diff: int = 1,
    min_disparity: int = 0,
) -> np.ndarray:
    """Left-image disparity (px, float32) by OpenCV semi-global block matching (3-way); NaN = no match."""
    cn = 3 if left.ndim == 3 else 1
    sgbm = cv2.StereoSGBM_create(
        minDisparity=min_disparity,
        numDisparities=num_disparities,
        blockSize=block_size,
        P1=8 * cn * block_size**2,
        P2=32 * cn * block_size**2,
        disp12MaxDiff=disp12_max_diff,
        uniquenessRatio=uniqueness,
        speckleWindowSize=speckle_window,
        speckleRange=speckle_range,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    raw = sgbm.compute(np.ascontiguousarray(left), np.ascontiguousarray(right))
    disp = raw.astype(np.float32) / 16.0
    disp[raw <= (min_disparity * 16)] = np.nan  # OpenCV marks no-match as minDisparity - 1
    return disp


def disparity_to_depth(disp: np.ndarray, focal: float, baseline: float, doffs: float = 0.0) -> np.ndarray:
    """Metric depth Z = baseline * f / (d + doffs); 0 where the disparity is invalid."""
    den = disp + doffs
    ok = np.isfinite(den) & (den > 0)
    return np.where(ok, baseline * focal / np.where(ok, den, 1.0), 0.0).astype(np.float32)


class StereoDepth(Annotator):
    """Metric depth of the left camera of a rectified stereo pair by SGBM, Z = b f / (d + doffs).

    The pair comes from the episode's ``meta["stereo"]`` (``left``, ``right``, ``baseline_m``,
    optional ``doffs_px``) or from the parameters; cameras named ``left``/``right`` are found too.
    """

    name: ClassVar[str] = "depth.stereo"
    kind: ClassVar[str] = "depth"
    version: ClassVar[str] = "1.0"
    description: ClassVar[str] = "stereo depth by OpenCV SGBM on rectified pairs"
    model_id: ClassVar[str] = f"opencv-sgbm-3way (OpenCV {cv2.__version__})"
    outputs: ClassVar[dict[str, dict]] = DEPTH_OUT
    params: ClassVar[dict[str, Any]] = {
        "left": "auto",
        "right": "auto",
        "baseline": 0.0,
        "doffs": 0.0,
        "num_disparities": 128,
        "block_size": 5,
        "uniqueness": 10,
        "speckle_window": 100,
        "speckle_range": 2,
    }
    batch_size: ClassVar[int] = 8

    def validate(self) -> None:
        """Check num_disparities and block_size."""
        if self.p["num_disparities"] <= 0 or self.p["num_disparities"] % 16:
            raise AnnotatorError(
                f"depth.stereo: num_disparities must be a positive multiple of 16, got {self.p['num_disparities']}"
            )
        if self.p["block_size"] < 1 or self.p["block_size"] % 2 == 0:
            raise AnnotatorError(f"depth.stereo: block_size must be odd, got {self.p['block_size']}")

    def rig(self, episode: dict[str, Any]) -> tuple[str, str, float, float]:
        """(left camera, right camera, baseline m, doffs px) of the episode, or SkipEpisode."""
        meta = episode.get("meta") or "{}"
        stereo = (json.loads(meta) if isinstance(meta, str) else meta).get("stereo") or {}
        cams = list(episode["cameras"])
        left = (
            self.p["left"]
            if self.p["left"] != "auto"
            else stereo.get("left") or next((c for c in cams if c.endswith("left")), None)
        )
        right = (
            self.p["right"]
            if self.p["right"] != "auto"
            else stereo.get("right") or next((c for c in cams if c.endswith("right")), None)
        )
        baseline = self.p["baseline"] or float(stereo.get("baseline_m", 0.0))
        doffs = self.p["doffs"] or float(stereo.get("doffs_px", 0.0))
        e = episode["episode"]
        if not left or not right or left not in cams or right not in cams or left == right:
            raise SkipEpisode(
                f"episode {e} has no stereo pair (cameras {cams}; set meta.stereo.left/right or --param left=,right=)"
            )
        if baseline <= 0:
            raise SkipEpisode(
                f"episode {e}: stereo baseline unknown (set meta.stereo.baseline_m or --param baseline=METRES)"
            )
        return left, right, baseline, doffs

    def check_dataset(self, episodes: list[dict[str, Any]]) -> None:
        """Skip the dataset when no episode has two cameras."""
        if not any(len(e["cameras"]) >= 2 for e in episodes):
            raise SkipEpisode("no episode has two cameras; depth.stereo needs a rectified left/right pair")

    def check_episode(self, episode: dict[str, Any], covered: dict[str, set[int]]) -> None:
        """Skip an episode without a usable stereo rig."""
        self.rig(episode)

    def target_cameras(self, episode: dict[str, Any]) -> list[str]:
        """Only the left camera of the rig gets depth."""
        return [self.rig(episode)[0]]

    def reads(self, episode: dict[str, Any], camera: str) -> dict[str, tuple[str, str]]:
        """Both images of the rig and the left camera's intrinsics."""
        left, right, _, _ = self.rig(episode)
        return {"rgb": (left, "rgb"), "rgb_right": (right, "rgb"), "intrinsics": (left, "intrinsics")}

    def process(self, batch: dict[str, np.ndarray], ctx: EpisodeContext) -> dict[str, np.ndarray]:
        """Depth of the left camera for every frame of the batch."""
        _, _, baseline, doffs = self.rig(ctx.episode)
        out = []
        for i in range(ctx.count):
            K = batch["intrinsics"][i]
            if not np.isfinite(K).all():
                raise SkipEpisode(f"frame {ctx.start + i} has no intrinsics for the left camera")
            disp = sgbm_disparity(
                batch["rgb"][i],
                batch["rgb_right"][i],
                self.p["num_disparities"],
                self.p["block_size"],
                self.p["uniqueness"],
                self.p["speckle_window"],
                self.p["speckle_range"],
            )
            out.append(disparity_to_depth(disp, float(K[0, 0]), baseline, doffs))
        return {"depth": np.stack(out)}
