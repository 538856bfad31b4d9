"""Depth annotators: sensor depth pass-through, stereo SGBM, and monocular Depth Anything (transformers).

All write ``depth`` (depth16: metres, 0 = invalid / hole). Monocular predictions are made
metric by a robust least-squares fit against sparse metric depth (the sensor's, or
another depth annotation): scale and shift in disparity space for relative models,
scale only for metric models.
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

DEPTH_OUT = {"depth": {"codec": "depth16"}}
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


def depth_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """AbsRel, delta1 (max ratio < 1.25) and RMSE (m) on pixels valid in both; coverage of valid GT."""
    ok_gt = np.isfinite(gt) & (gt > 0)
    ok = ok_gt & np.isfinite(pred) & (pred > 0)
    if not ok.any():
        return {"absrel": float("nan"), "delta1": float("nan"), "rmse_m": float("nan"), "coverage": 0.0}
    p, g = pred[ok].astype(np.float64), gt[ok].astype(np.float64)
    return {
        "absrel": float(np.mean(np.abs(p - g) / g)),
        "delta1": float(np.mean(np.maximum(p / g, g / p) < 1.25)),
        "rmse_m": float(np.sqrt(np.mean((p - g) ** 2))),
        "coverage": float(ok.sum() / ok_gt.sum()),
    }


# ----- sensor -------------------------------------------------------------------------------------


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
        if not any(e.get("has_depth") for e in episodes):
            raise SkipEpisode("no episode has sensor depth in its frames")

    def check_episode(self, episode: dict[str, Any], covered: dict[str, set[int]]) -> None:
        if not episode.get("has_depth"):
            raise SkipEpisode(f"episode {episode['episode']} has no sensor depth")

    def process(self, batch: dict[str, np.ndarray], ctx: EpisodeContext) -> dict[str, np.ndarray]:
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


# ----- stereo -------------------------------------------------------------------------------------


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
        if not any(len(e["cameras"]) >= 2 for e in episodes):
            raise SkipEpisode("no episode has two cameras; depth.stereo needs a rectified left/right pair")

    def check_episode(self, episode: dict[str, Any], covered: dict[str, set[int]]) -> None:
        self.rig(episode)

    def target_cameras(self, episode: dict[str, Any]) -> list[str]:
        return [self.rig(episode)[0]]

    def reads(self, episode: dict[str, Any], camera: str) -> dict[str, tuple[str, str]]:
        left, right, _, _ = self.rig(episode)
        return {"rgb": (left, "rgb"), "rgb_right": (right, "rgb"), "intrinsics": (left, "intrinsics")}

    def process(self, batch: dict[str, np.ndarray], ctx: EpisodeContext) -> dict[str, np.ndarray]:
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


# ----- monocular ----------------------------------------------------------------------------------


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
        saved = self.p["weights"]
        self.p["weights"] = ""
        try:
            label = super().variant_label()
        finally:
            self.p["weights"] = saved
        name = os.path.basename(os.path.normpath(saved)) if saved else ""
        return "-".join(x for x in (name, label) if x) or None

    def weights_hint(self) -> str:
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
        return self.config().get("depth_estimation_type", "relative") == "metric"

    def model_info(self) -> dict[str, Any]:
        cfg = self.config()
        arch = ",".join(cfg.get("architectures") or [cfg.get("model_type", "?")])
        return {
            **super().model_info(),
            "model_id": f"{arch} ({cfg.get('depth_estimation_type', 'relative')})",
            "depth_type": cfg.get("depth_estimation_type", "relative"),
        }

    def check_episode(self, episode: dict[str, Any], covered: dict[str, set[int]]) -> None:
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
