"""Scene flow from depth, optical flow and intrinsics (the exact formula of FORMAT.md), plus object motion.

``P_t = D_t(u,v) K_t^-1 [u, v, 1]``, ``P_t+1 = D_t+1(u+du, v+dv) K_t+1^-1 [u+du, v+dv, 1]``,
``sceneflow = P_t+1 - P_t`` (coordinates in the camera of t and of t+1: with a moving camera
it contains ego-motion). With camera poses T (camera-to-world) the object motion is
``(T_t^-1 T_t+1) P_t+1 - P_t``: the point's own displacement in the axes of camera t, zero
on static surfaces. D_t+1 is sampled bilinearly in inverse depth (exact on planes); where
the four depth samples around the target disagree (a depth edge) the value is invalid.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from annotators.base import Input, PairAnnotator, SkipEpisode
from datasets4d.util.geometry import pixel_grid, unproject

# float16: ~0.01 mm rounding on centimetre motions, half the bytes and half the zlib time of float32
RAW_F16 = {"codec": "raw", "dtype": "float16", "compress": True}


def sample_depth(depth: np.ndarray, u: np.ndarray, v: np.ndarray, edge_tol: float = 0.05) -> np.ndarray:
    """Depth at sub-pixel positions: bilinear in inverse depth; NaN outside, on holes and across depth edges."""
    h, w = depth.shape
    inside = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    uu, vv = np.where(inside, u, 0.0), np.where(inside, v, 0.0)
    x0 = np.clip(np.floor(uu).astype(np.int64), 0, max(w - 2, 0))
    y0 = np.clip(np.floor(vv).astype(np.int64), 0, max(h - 2, 0))
    fx, fy = uu - x0, vv - y0
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    corners = [(y0, x0, (1 - fx) * (1 - fy)), (y0, x1, fx * (1 - fy)), (y1, x0, (1 - fx) * fy), (y1, x1, fx * fy)]
    d = np.asarray(depth, np.float64)
    inv_sum = np.zeros_like(uu)
    bad = ~inside
    lo, hi = np.full_like(uu, np.inf), np.zeros_like(uu)
    for yy, xx, wt in corners:
        z = d[yy, xx]
        used = wt > 1e-9  # a corner with no weight cannot spoil the sample
        ok = np.isfinite(z) & (z > 0)
        bad |= used & ~ok
        zs = np.where(ok, z, 1.0)
        inv_sum += np.where(used & ok, wt / zs, 0.0)
        lo = np.where(used & ok, np.minimum(lo, zs), lo)
        hi = np.where(used & ok, np.maximum(hi, zs), hi)
    bad |= hi > lo * (1.0 + edge_tol)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = 1.0 / inv_sum
    out[bad | ~np.isfinite(out)] = np.nan
    return out


def scene_flow(
    depth_t: np.ndarray,
    depth_t1: np.ndarray,
    flow: np.ndarray,
    K_t: np.ndarray,
    K_t1: np.ndarray,
    edge_tol: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
    """(sceneflow, P_t+1) as HxWx3 float64: NaN unless both depths and the flow are valid."""
    h, w = depth_t.shape
    u, v = pixel_grid(h, w)
    p_t = unproject(depth_t, K_t, u, v)
    u1, v1 = u + flow[..., 0], v + flow[..., 1]
    z1 = sample_depth(depth_t1, u1, v1, edge_tol)
    p_t1 = unproject(z1, K_t1, u1, v1)
    return p_t1 - p_t, p_t1


def object_motion(p_t: np.ndarray, p_t1: np.ndarray, pose_t: np.ndarray, pose_t1: np.ndarray) -> np.ndarray:
    """Ego-motion compensated motion (T_t^-1 T_t+1) P_t+1 - P_t, in the axes of camera t."""
    rel = np.linalg.inv(np.asarray(pose_t, np.float64)) @ np.asarray(pose_t1, np.float64)
    return p_t1 @ rel[:3, :3].T + rel[:3, 3] - p_t


def epe3d(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """3D end-point error (m) and Acc3DS (fraction with error < 5 cm or < 5 % of |gt|) over pixels valid in both."""
    ok_gt = np.isfinite(gt).all(axis=-1)
    ok = ok_gt & np.isfinite(pred).all(axis=-1)
    if not ok.any():
        return {"epe3d_m": float("nan"), "acc3ds": float("nan"), "acc3dr": float("nan"), "coverage": 0.0}
    err = np.linalg.norm(pred[ok] - gt[ok], axis=-1)
    rel = err / np.maximum(np.linalg.norm(gt[ok], axis=-1), 1e-12)
    return {
        "epe3d_m": float(err.mean()),
        "median_m": float(np.median(err)),
        "acc3ds": float(np.mean((err < 0.05) | (rel < 0.05))),  # strict (FlowNet3D / HPLFlowNet convention)
        "acc3dr": float(np.mean((err < 0.1) | (rel < 0.1))),  # relaxed
        "coverage": float(ok.sum() / max(ok_gt.sum(), 1)),
    }


class SceneFlow(PairAnnotator):
    """Scene flow (and object motion when poses exist) from a depth input, a flow input and intrinsics."""

    name: ClassVar[str] = "sceneflow"
    kind: ClassVar[str] = "sceneflow"
    version: ClassVar[str] = "1.0"
    description: ClassVar[str] = "exact scene flow from depth + optical flow (+ ego-motion compensated object motion)"
    model_id: ClassVar[str] = "geometric (depth, flow, intrinsics, poses)"
    frame_inputs: ClassVar[tuple[str, ...]] = ("intrinsics",)
    sources: ClassVar[dict[str, Input]] = {
        "depth": Input("depth", "depth"),
        "flow": Input("flow", "flow"),
        "pose": Input("pose", "pose", required=False),
    }
    params: ClassVar[dict[str, Any]] = {"edge_tol": 0.05}
    batch_size: ClassVar[int] = 16

    def output_columns(self) -> dict[str, dict]:
        """Scene flow, and object motion when a pose input is resolved."""
        cols = {"sceneflow": RAW_F16}
        if self.inputs.get("pose", "none") != "none":
            cols["object_motion"] = RAW_F16
        return cols

    def process_pair(self, a: dict, b: dict, t: int) -> dict[str, np.ndarray]:
        """Scene flow (and object motion) of frame t from the pair t, t+1."""
        K_t, K_t1 = a["intrinsics"], b["intrinsics"]
        if not (np.isfinite(K_t).all() and np.isfinite(K_t1).all()):
            raise SkipEpisode(f"frame {t} has no camera intrinsics")
        sf, p_t1 = scene_flow(a["depth"], b["depth"], a["flow"], K_t, K_t1, self.p["edge_tol"])
        out = {"sceneflow": sf.astype(np.float32)}
        if "object_motion" in self.output_columns():
            if "pose" in a and np.isfinite(a["pose"]).all() and np.isfinite(b["pose"]).all():
                p_t = p_t1 - sf
                out["object_motion"] = object_motion(p_t, p_t1, a["pose"], b["pose"]).astype(np.float32)
            else:
                out["object_motion"] = np.full(sf.shape, np.nan, np.float32)
        return out

    def last_frame(self, a: dict) -> dict[str, np.ndarray]:
        """All-NaN outputs for the episode's last frame."""
        h, w = a["depth"].shape
        return {c: np.full((h, w, 3), np.nan, np.float32) for c in self.output_columns()}
