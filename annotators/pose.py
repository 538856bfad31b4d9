"""Camera pose by KISS-ICP odometry on point clouds unprojected from depth.

KISS-ICP's defaults are for outdoor LiDAR (100 m range, 2 m initial threshold, 0.1 m
minimum motion); a depth camera sees 0.2-5 m, so the range, voxel size and thresholds
here are scaled down accordingly (see ENVIRONMENT.md). The output is camera-to-world per
frame (world = the first frame's camera) and a quality flag.
"""

from __future__ import annotations

from typing import Any, ClassVar

import cv2
import numpy as np

from annotators.base import Annotator, AnnotatorError, EpisodeContext, Input, SkipEpisode
from datasets4d.util.geometry import unproject


def depth_cloud(depth: np.ndarray, K: np.ndarray, stride: int, min_range: float, max_range: float) -> np.ndarray:
    """Nx3 float64 points of every stride-th pixel with a valid depth within [min_range, max_range]."""
    d = np.asarray(depth, np.float64)[::stride, ::stride]
    v, u = np.mgrid[0 : depth.shape[0] : stride, 0 : depth.shape[1] : stride].astype(np.float64)
    pts = unproject(d, K, u, v).reshape(-1, 3)
    r = np.linalg.norm(pts, axis=1)
    return pts[np.isfinite(r) & (r >= min_range) & (r <= max_range)]


def relative_pose_error(est: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """RPE between consecutive frames: translation (cm) and rotation (degrees), mean and RMSE."""
    t_err, r_err = [], []
    for i in range(len(gt) - 1):
        d_gt = np.linalg.inv(gt[i]) @ gt[i + 1]
        d_est = np.linalg.inv(est[i]) @ est[i + 1]
        e = np.linalg.inv(d_gt) @ d_est
        t_err.append(np.linalg.norm(e[:3, 3]) * 100.0)
        r_err.append(np.degrees(np.arccos(np.clip((np.trace(e[:3, :3]) - 1) / 2, -1.0, 1.0))))
    t, r = np.array(t_err), np.array(r_err)
    return {
        "rpe_trans_cm": float(t.mean()),
        "rpe_trans_rmse_cm": float(np.sqrt((t**2).mean())),
        "rpe_rot_deg": float(r.mean()),
        "rpe_rot_rmse_deg": float(np.sqrt((r**2).mean())),
        "gt_step_cm": float(
            np.mean([np.linalg.norm((np.linalg.inv(gt[i]) @ gt[i + 1])[:3, 3]) for i in range(len(gt) - 1)]) * 100
        ),
    }


def visual_motion(
    grey0: np.ndarray, depth0: np.ndarray, grey1: np.ndarray, K: np.ndarray, features: int = 3000, min_inliers: int = 30
) -> np.ndarray | None:
    """Relative pose (camera 1 to camera 0) from ORB matches and PnP on frame 0's depth; None if unsure.

    KISS-ICP matches points within about one voxel of their prediction, so a fast camera
    (a depth camera moving tens of cm between frames) needs a better first guess than
    constant velocity; this is that guess, refined by the ICP. Two match sets are tried
    (Lowe's ratio test, mutual best matches); the PnP with more inliers wins.
    """
    orb = cv2.ORB_create(features)
    k0, d0 = orb.detectAndCompute(grey0, None)
    k1, d1 = orb.detectAndCompute(grey1, None)
    if d0 is None or d1 is None or len(k0) < min_inliers or len(k1) < min_inliers:
        return None
    knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(d0, d1, k=2)
    candidates = [
        [p[0] for p in knn if len(p) == 2 and p[0].distance < 0.75 * p[1].distance],
        cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(d0, d1),
    ]
    best, best_inliers = None, min_inliers - 1
    for matches in candidates:
        found = _pnp(matches, k0, k1, depth0, K, min_inliers)
        if found is not None and found[1] > best_inliers:
            best, best_inliers = found
    return best


def _pnp(matches, k0, k1, depth0: np.ndarray, K: np.ndarray, min_inliers: int) -> tuple[np.ndarray, int] | None:
    """(pose of camera 1 in camera 0, inlier count) by RANSAC PnP on matched keypoints with depth in frame 0."""
    if len(matches) < min_inliers:
        return None
    p0 = np.array([k0[m.queryIdx].pt for m in matches], np.float64)
    p1 = np.array([k1[m.trainIdx].pt for m in matches], np.float64)
    z = depth0[
        np.clip(np.rint(p0[:, 1]).astype(int), 0, depth0.shape[0] - 1),
        np.clip(np.rint(p0[:, 0]).astype(int), 0, depth0.shape[1] - 1),
    ].astype(np.float64)
    ok = np.isfinite(z) & (z > 0)
    if ok.sum() < min_inliers:
        return None
    X0 = unproject(z[ok][:, None], K, p0[ok, :1], p0[ok, 1:]).reshape(-1, 3)
    found, rvec, tvec, inliers = cv2.solvePnPRansac(
        X0, p1[ok], np.asarray(K, np.float64), None, reprojectionError=3.0, iterationsCount=500
    )
    if not found or inliers is None or len(inliers) < min_inliers:
        return None
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    return np.linalg.inv(T), len(inliers)  # PnP maps camera-0 points into camera 1; camera 1's pose is the inverse


class KissIcpPose(Annotator):
    """KISS-ICP odometry on depth-unprojected clouds, configured for depth-camera scale."""

    name: ClassVar[str] = "pose.kissicp"
    kind: ClassVar[str] = "pose"
    version: ClassVar[str] = "1.0"
    description: ClassVar[str] = "camera pose by KISS-ICP on depth point clouds"
    frame_inputs: ClassVar[tuple[str, ...]] = ("rgb", "intrinsics")
    sources: ClassVar[dict[str, Input]] = {"depth": Input("depth", "depth")}
    outputs: ClassVar[dict[str, dict]] = {
        "pose": {"codec": "raw", "dtype": "float64"},  # 4x4 camera-to-world
        "ok": {"codec": "raw", "dtype": "uint8"},  # quality flag: 1 = registered with enough points, plausible step
        "points": {"codec": "raw", "dtype": "int32"},  # points used for registration
    }
    params: ClassVar[dict[str, Any]] = {
        # depth-camera scale (KISS-ICP's LiDAR defaults: 1 m voxels, 2 m threshold, 0.1 m minimum motion)
        "voxel_size": 0.02,
        "min_range": 0.15,
        "max_range": 4.0,
        "stride": 2,
        "initial_threshold": 0.02,
        "min_motion": 0.001,
        "min_points": 200,
        "max_step": 1.0,
        "init": "visual",  # first guess per frame: visual (ORB + PnP, falls back to velocity) or velocity
    }
    batch_size: ClassVar[int] = 16

    @property
    def model_id(self) -> str:  # type: ignore[override]
        """KISS-ICP and its installed version."""
        from importlib.metadata import version

        return f"kiss-icp {version('kiss-icp')}"

    def model_info(self) -> dict[str, Any]:
        """Provenance, with the KISS-ICP version as the model id."""
        return {**super().model_info(), "model_id": self.model_id}

    def check_dataset(self, episodes: list[dict[str, Any]]) -> None:
        """Skip the dataset when depth must come from the frames and none has any."""
        if self.inputs.get("depth") == "frames" and not any(e.get("has_depth") for e in episodes):
            raise SkipEpisode("no episode has depth; KISS-ICP needs depth (add depth.stereo or depth.mono first)")

    def begin(self, ctx: EpisodeContext) -> None:
        """A fresh KISS-ICP odometry, configured for depth-camera scale, for the episode."""
        from kiss_icp.config import load_config
        from kiss_icp.kiss_icp import KissICP

        cfg = load_config(None)
        cfg.data.max_range = self.p["max_range"]
        cfg.data.min_range = self.p["min_range"]
        cfg.data.deskew = False  # frames are instantaneous captures, not sweeps
        cfg.mapping.voxel_size = self.p["voxel_size"]
        cfg.adaptive_threshold.initial_threshold = self.p["initial_threshold"]
        cfg.adaptive_threshold.min_motion_th = self.p["min_motion"]
        self.icp = KissICP(cfg)
        self.previous: tuple[np.ndarray, np.ndarray] | None = None  # grey image and depth of the last frame

    def validate(self) -> None:
        """Check the init parameter."""
        if self.p["init"] not in ("visual", "velocity"):
            raise AnnotatorError(f"pose.kissicp: init must be visual or velocity, got {self.p['init']!r}")

    def process(self, batch: dict[str, np.ndarray], ctx: EpisodeContext) -> dict[str, np.ndarray]:
        """Pose, quality flag and point count of every frame, registered in order."""
        poses, oks, counts = [], [], []
        for i in range(ctx.count):
            K = batch["intrinsics"][i]
            if not np.isfinite(K).all():
                raise SkipEpisode(f"frame {ctx.start + i} has no camera intrinsics")
            cloud = depth_cloud(batch["depth"][i], K, self.p["stride"], self.p["min_range"], self.p["max_range"])
            before = self.icp.last_pose.copy()
            grey = cv2.cvtColor(np.ascontiguousarray(batch["rgb"][i]), cv2.COLOR_RGB2GRAY)
            if self.p["init"] == "visual" and self.previous is not None:
                guess = visual_motion(self.previous[0], self.previous[1], grey, K)
                if guess is not None:
                    self.icp.last_delta = guess  # KISS-ICP predicts last_pose @ last_delta
            self.previous = (grey, batch["depth"][i])
            if len(cloud) >= 3:
                _, source = self.icp.register_frame(cloud, np.zeros(0))
                used = len(source)
            else:  # nothing to register: keep the constant-velocity prediction
                self.icp.last_pose = self.icp.last_pose @ self.icp.last_delta
                used = 0
            step = np.linalg.norm((np.linalg.inv(before) @ self.icp.last_pose)[:3, 3])
            poses.append(self.icp.last_pose.copy())
            oks.append(np.uint8(used >= self.p["min_points"] and step <= self.p["max_step"]))
            counts.append(np.int32(used))
        return {"pose": np.stack(poses), "ok": np.array(oks, np.uint8), "points": np.array(counts, np.int32)}
