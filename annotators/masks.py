"""Dynamic-object masks from ego-motion compensated scene flow (object motion).

A pixel is dynamic where its own 3D displacement between t and t+1 (camera motion removed)
exceeds a threshold; a morphological opening and a minimum blob area remove isolated noise.
"""

from __future__ import annotations

from typing import Any, ClassVar

import cv2
import numpy as np

from annotators.base import Annotator, EpisodeContext, Input


def dynamic_mask(
    motion: np.ndarray, threshold: float | np.ndarray, open_px: int = 1, min_area: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """(dynamic, valid) uint8 masks from an HxWx3 object-motion field (NaN = unknown); threshold per pixel or one."""
    valid = np.isfinite(motion).all(axis=-1)
    speed = np.linalg.norm(np.where(valid[..., None], motion, 0.0), axis=-1)
    dyn = (valid & (speed > threshold)).astype(np.uint8)
    if open_px > 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * open_px + 1, 2 * open_px + 1))
        dyn = cv2.morphologyEx(dyn, cv2.MORPH_OPEN, kernel)
    if min_area > 0 and dyn.any():
        n, labels, stats, _ = cv2.connectedComponentsWithStats(dyn, connectivity=8)
        small = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] < min_area)
        dyn[np.isin(labels, small[small > 0])] = 0
    return dyn, valid.astype(np.uint8)


def mask_iou(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Intersection over union of two boolean masks (over `valid` pixels when given)."""
    p, g = pred.astype(bool), gt.astype(bool)
    if valid is not None:
        p, g = p & valid.astype(bool), g & valid.astype(bool)
    union = (p | g).sum()
    return float((p & g).sum() / union) if union else 1.0


def motion_threshold(
    threshold: float, flow_noise_px: float, depth: np.ndarray | None, K: np.ndarray | None
) -> float | np.ndarray:
    """Per-pixel threshold max(threshold, flow_noise_px * Z / f).

    A flow error of e px moves a point at depth Z by about e Z / f.
    """
    if depth is None or K is None or flow_noise_px <= 0 or not np.isfinite(K).all():
        return threshold
    return np.maximum(threshold, flow_noise_px * np.asarray(depth, np.float64) / float(K[0, 0]))


class DynamicMask(Annotator):
    """Moving-object masks: |object motion| above a threshold that grows with depth, cleaned morphologically.

    The threshold is ``max(threshold, flow_noise_px * Z / f)`` where depth is known: the
    metric error of scene flow from a flow error of a pixel grows linearly with depth.
    """

    name: ClassVar[str] = "mask.dynamic"
    kind: ClassVar[str] = "mask"
    version: ClassVar[str] = "1.0"
    description: ClassVar[str] = "dynamic-object masks from ego-motion compensated scene flow"
    model_id: ClassVar[str] = "threshold on object motion"
    frame_inputs: ClassVar[tuple[str, ...]] = ("intrinsics",)
    sources: ClassVar[dict[str, Input]] = {
        "sceneflow": Input("sceneflow", "object_motion"),
        "depth": Input("depth", "depth", required=False),
    }
    outputs: ClassVar[dict[str, dict]] = {"dynamic": {"codec": "png"}, "valid": {"codec": "png"}}
    params: ClassVar[dict[str, Any]] = {"threshold": 0.004, "flow_noise_px": 2.0, "open_px": 1, "min_area": 16}
    batch_size: ClassVar[int] = 32

    def process(self, batch: dict[str, np.ndarray], ctx: EpisodeContext) -> dict[str, np.ndarray]:
        """Dynamic and valid masks of every frame."""
        dyn, val = [], []
        for i, motion in enumerate(batch["sceneflow"]):
            depth = batch["depth"][i] if "depth" in batch else None
            tau = motion_threshold(self.p["threshold"], self.p["flow_noise_px"], depth, batch["intrinsics"][i])
            d, v = dynamic_mask(motion, tau, self.p["open_px"], self.p["min_area"])
            dyn.append(d)
            val.append(v)
        return {"dynamic": np.stack(dyn), "valid": np.stack(val)}
