"""Camera poses: world <- camera through the tf tree (tf, tf_static and chosen pose topics).

A pose is looked up from the image's `frame_id` (an optical frame, i.e. OpenCV axes) to the fixed
frame (`fixed_frame`, default the root of the reference camera's tree), at each camera's own stamps.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from datasets4d.errors import SourceError
from datasets4d.sources.ros.cameras import Camera
from datasets4d.sources.ros.scan import LogContents
from datasets4d.sources.ros.sync import nearest_indices
from datasets4d.sources.ros.tf import TfTree


def add_pose_topics(
    c: LogContents, cams: list[Camera], selected: list[str] | None, option: str | None, pose_frame: str | None
) -> list[str]:
    """Pose topics become tf edges: explicitly chosen ones, or one PoseStamped when tf leaves the camera unconnected."""
    if option:
        chosen = [option]
    elif selected is not None:
        chosen = [t for t in c.poses if t in selected]
    else:
        ref = cams[0].frame_id
        chosen = sorted(c.poses)[:1] if ref not in c.tf.parent and len(c.poses) == 1 else []
    for t in chosen:
        if t not in c.poses:
            raise SourceError(f"pose topic {t} has no PoseStamped/Odometry messages")
        for rec in c.poses[t]:
            if not rec.child:
                rec.child = pose_frame or cams[0].frame_id
            c.tf.add(rec, source=t)
    return chosen


@dataclass
class CameraPoses:
    """Each camera's pose at each reference message, or None when tf cannot give every camera a pose."""

    by_camera: dict[str, list[np.ndarray | None]] | None  # camera -> pose per reference message (None: not found)
    found: np.ndarray  # per reference message: every camera's pose was found (or it has no partner message)
    meta: dict[str, Any]  # the episode meta's "pose"


def camera_poses(
    tf: TfTree,
    cams: list[Camera],
    stamps: dict[str, np.ndarray],
    secs: dict[str, np.ndarray],
    tolerance_s: float,
    fixed: str | None,
    pose_topics: list[str],
) -> CameraPoses:
    """Look every camera's pose up in `fixed` (None: the tf root) at its images matched to the reference's."""
    tf.max_extrapolation_ns = int(tolerance_s * 1e9)
    meta: dict[str, Any] = {"source": "tf" if not pose_topics else "tf+" + ",".join(pose_topics)}
    with_pose = [cam for cam in cams if cam.frame_id in tf.frames]
    if fixed is None and with_pose:
        fixed = tf.root(cams[0].frame_id) if cams[0] in with_pose else tf.root(with_pose[0].frame_id)
    ref = cams[0].topic
    found = np.ones(stamps[ref].size, bool)
    if not (with_pose and all(fixed in tf.frames and tf.connected(cam.frame_id, fixed) for cam in cams)):
        reason = (
            f"camera frame(s) {', '.join(cam.frame_id for cam in cams if cam not in with_pose)} not in tf"
            if len(with_pose) < len(cams)
            else f"no tf chain from {cams[0].frame_id} to {fixed}"
        )
        meta.update({"fixed_frame": None, "reason": reason})
        return CameraPoses(None, found, meta)
    by_camera: dict[str, list[np.ndarray | None]] = {}
    for cam in cams:
        # a frame whose camera pose cannot be looked up (outside the tf samples) is dropped
        idx = np.arange(found.size) if cam.topic == ref else nearest_indices(secs[ref], secs[cam.topic], tolerance_s)[0]
        poses = [None if i < 0 else tf.lookup(fixed, cam.frame_id, int(stamps[cam.topic][i])) for i in idx]
        found &= np.array([T is not None or i < 0 for T, i in zip(poses, idx)], bool)
        by_camera[cam.name] = poses
    meta.update({"fixed_frame": fixed, "frames": {cam.name: tf.chain(cam.frame_id) for cam in cams}})
    return CameraPoses(by_camera, found, meta)
