"""Monocular depth: Depth Anything (V2 and relatives) through transformers, aligned to metric depth.

The model loads from a local folder only. Relative (disparity-like) predictions get a robust
scale and shift in disparity space against sparse metric reference depth; metric models a
scale only (or none without a reference).
"""

from __future__ import annotations

import json
import os
from typing import Any, ClassVar

import cv2
import numpy as np

from annotators.base import (
    Annotator,
    AnnotatorError,
    EpisodeContext,
    Input,
    SkipEpisode,
    import_transformers,
    torch_device,
)
from annotators.depth import DEPTH_OUT

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


def robust_fit(x: np.ndarray, y: np.ndarray, shift: bool = True, iters: int = 5, k: float = 3.0) -> tuple[float, float]:
    """Least squares y ~ s x (+ b), refit on inliers within k robust sigmas of the residuals (MAD)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    keep = np.isfinite(x) & np.isfinite(y)
    s, b = 1.0, 0.0
    for _ in range(iters):
        xs, ys = x[keep], y[keep]
        if len(xs) < 2:
            break
        if shift:
            A = np.stack([xs, np.ones_like(xs)], 1)
            s, b = np.linalg.lstsq(A, ys, rcond=None)[0]
        else:
            s, b = float(xs @ ys / max(xs @ xs, 1e-12)), 0.0
        r = y - (s * x + b)
        sigma = 1.4826 * np.median(np.abs(r[keep] - np.median(r[keep]))) + 1e-12
        new = np.isfinite(r) & (np.abs(r) <= k * sigma)
        if new.sum() < 2 or (new == keep).all():
            break
        keep = new
    return float(s), float(b)


def align_to_metric(
    pred: np.ndarray,
    reference: np.ndarray | None,
    metric_model: bool,
    stride: int = 8,
    min_points: int = 20,
    max_depth: float = 20.0,
) -> tuple[np.ndarray, dict[str, float]]:
    """Metric depth from a monocular prediction: scale (metric models) or scale+shift in disparity (relative).

    `reference`: metric depth (0 = unknown) sampled every `stride` pixels as the sparse anchor.
    Returns the depth (0 = invalid) and the fit.
    """
    pred = np.asarray(pred, np.float64)
    if reference is None:
        if not metric_model:
            raise SkipEpisode("a relative-depth model needs metric reference depth to align to")
        depth = pred
        fit = {"scale": 1.0, "shift": 0.0, "points": 0}
    else:
        ref = np.asarray(reference, np.float64)[::stride, ::stride]
        p = pred[::stride, ::stride]
        ok = np.isfinite(ref) & (ref > 0) & np.isfinite(p)
        if ok.sum() < min_points:
            if not metric_model:
                raise SkipEpisode(
                    f"only {int(ok.sum())} reference depth points to align a relative model (need {min_points})"
                )
            depth, fit = pred, {"scale": 1.0, "shift": 0.0, "points": int(ok.sum())}
        elif metric_model:
            s, _ = robust_fit(p[ok], ref[ok], shift=False)
            depth, fit = s * pred, {"scale": s, "shift": 0.0, "points": int(ok.sum())}
        else:
            s, b = robust_fit(p[ok], 1.0 / ref[ok], shift=True)
            disp = s * pred + b
            with np.errstate(divide="ignore", invalid="ignore"):
                depth = np.where(disp > 0, 1.0 / disp, 0.0)
            fit = {"scale": s, "shift": b, "points": int(ok.sum())}
    depth = np.where(np.isfinite(depth) & (depth > 0) & (depth <= max_depth), depth, 0.0)
    return depth.astype(np.float32), fit


class MonoDepth(Annotator):
    """Depth Anything (V2 and relatives) through transformers from a local folder, aligned to metric depth."""

    name: ClassVar[str] = "depth.mono"
    kind: ClassVar[str] = "depth"
    version: ClassVar[str] = "1.0"
    description: ClassVar[str] = (
        "monocular depth (Depth Anything via transformers, local weights) with metric alignment"
    )
    outputs: ClassVar[dict[str, dict]] = DEPTH_OUT
    sources: ClassVar[dict[str, Input]] = {"reference": Input("depth", "depth", required=False)}
    params: ClassVar[dict[str, Any]] = {
        "weights": "",
        "input_size": 518,
        "sparse_stride": 8,
        "min_points": 20,
        "max_depth": 20.0,
        "device": "auto",
        "images_per_batch": 4,
    }
    weights_param: ClassVar[str | None] = "weights"
    batch_size: ClassVar[int] = 8

    def variant_label(self) -> str | None:
        """The weights folder's name and the non-default parameters."""
        saved = self.p["weights"]
        self.p["weights"] = ""
        try:
            label = super().variant_label()
        finally:
            self.p["weights"] = saved
        name = os.path.basename(os.path.normpath(saved)) if saved else ""
        return "-".join(x for x in (name, label) if x) or None

    def weights_hint(self) -> str:
        """What the weights folder must hold."""
        return "a transformers folder with config.json + model.safetensors, e.g. Depth-Anything-V2-Small-hf"

    def config(self) -> dict[str, Any]:
        """The model's config.json (read without loading the model)."""
        path = os.path.join(self.weights_path(), "config.json")
        try:
            with open(path) as f:
                return json.load(f)
        except (OSError, ValueError) as e:
            raise AnnotatorError(f"depth.mono: cannot read {path} ({e})") from None

    def metric_model(self) -> bool:
        """Whether the model predicts metric depth (its config's depth_estimation_type)."""
        return self.config().get("depth_estimation_type", "relative") == "metric"

    def model_info(self) -> dict[str, Any]:
        """Provenance, with the architecture and depth type from the model's config."""
        cfg = self.config()
        arch = ",".join(cfg.get("architectures") or [cfg.get("model_type", "?")])
        return {
            **super().model_info(),
            "model_id": f"{arch} ({cfg.get('depth_estimation_type', 'relative')})",
            "depth_type": cfg.get("depth_estimation_type", "relative"),
        }

    def check_episode(self, episode: dict[str, Any], covered: dict[str, set[int]]) -> None:
        """Skip an episode a relative model cannot make metric (no reference depth)."""
        super().check_episode(episode, covered)
        ref = self.inputs.get("reference", "none")
        has_ref = (
            episode.get("has_depth")
            if ref == "frames"
            else (ref != "none" and episode["episode"] in covered.get(ref, set()))
        )
        if not has_ref and not self.metric_model():
            raise SkipEpisode(
                f"episode {episode['episode']}: relative-depth model and no metric reference depth "
                "to align to (use a metric model, or --param reference=ANNOTATION)"
            )

    def setup(self) -> None:
        """Load the model from the local weights folder onto the device."""
        import_transformers()
        from transformers import AutoModelForDepthEstimation

        path = self.weights_path()
        try:
            model = AutoModelForDepthEstimation.from_pretrained(path, local_files_only=True)
        except Exception as e:
            raise AnnotatorError(
                f"depth.mono: cannot load a depth model from {path}: {str(e).splitlines()[0]}"
            ) from None
        self.device = torch_device(self.p["device"])
        self.model = model.eval().to(self.device)
        self.metric = self.metric_model()

    def predict(self, rgb: np.ndarray) -> np.ndarray:
        """Raw model output at image resolution ([N,H,W] float32; disparity-like or metres)."""
        import torch
        import torch.nn.functional as F

        n, h, w = rgb.shape[:3]
        scale = self.p["input_size"] / min(h, w)
        th, tw = (max(14, int(round(x * scale / 14)) * 14) for x in (h, w))
        out = []
        step = max(1, self.p["images_per_batch"])
        for s in range(0, n, step):
            imgs = [cv2.resize(im, (tw, th), interpolation=cv2.INTER_CUBIC) for im in rgb[s : s + step]]
            x = (np.stack(imgs).astype(np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
            x = torch.from_numpy(x).permute(0, 3, 1, 2).to(self.device)
            with torch.inference_mode():
                pred = self.model(pixel_values=x).predicted_depth
            pred = F.interpolate(pred[:, None].float(), size=(h, w), mode="bilinear", align_corners=False)[:, 0]
            out.append(pred.cpu().numpy())
        return np.concatenate(out)

    def process(self, batch: dict[str, np.ndarray], ctx: EpisodeContext) -> dict[str, np.ndarray]:
        """Metric depth of each frame: the prediction aligned to the reference depth where there is one."""
        pred = self.predict(batch["rgb"][: ctx.count])
        ref = batch.get("reference")
        out = []
        for i in range(ctx.count):
            d, _ = align_to_metric(
                pred[i],
                None if ref is None else ref[i],
                self.metric,
                self.p["sparse_stride"],
                self.p["min_points"],
                self.p["max_depth"],
            )
            out.append(d)
        return {"depth": np.stack(out)}
