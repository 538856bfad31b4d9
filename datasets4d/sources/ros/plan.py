"""Planning an episode from a log's contents: topics, the frame-by-frame sync plan, poses, intrinsics, state.

Topics are auto-detected by message type or chosen with the `topics` option; every frame is a
message of the reference camera with, within the tolerance, the nearest message of every other
stream (depth, other cameras, JointState) and a pose for every camera.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from datasets4d.errors import SourceError
from datasets4d.sources.ros.cameras import Camera, plan_cameras
from datasets4d.sources.ros.log import MessageLog
from datasets4d.sources.ros.options import parse_intrinsics, parse_topics
from datasets4d.sources.ros.poses import add_pose_topics, camera_poses
from datasets4d.sources.ros.scan import LogContents
from datasets4d.sources.ros.sync import SyncPlan, default_tolerance, synchronise


@dataclass
class EpisodePlan:
    """Which messages make each frame, and the per-frame poses, intrinsics and state."""

    cameras: list[Camera]
    stamps: dict[str, np.ndarray]  # stream -> stamps (ns) in time order
    order: dict[str, np.ndarray]  # stream -> message index of each sorted stamp
    keep: np.ndarray  # kept reference positions (in sorted order)
    match: dict[str, np.ndarray]
    poses: dict[str, np.ndarray] | None  # camera -> (N, 4, 4)
    intrinsics: dict[str, np.ndarray]  # camera -> (N, 3, 3)
    state: np.ndarray | None  # (N, D)
    report: dict[str, Any]
    meta: dict[str, Any]


def plan_episode(log: MessageLog, c: LogContents, options: dict[str, Any]) -> EpisodePlan:
    """Choose topics and compute the frame-by-frame sync plan, poses, intrinsics and state."""
    selected = parse_topics(options.get("topics"))  # topics absent from this log are ignored (one flag, many files)
    K_flag = parse_intrinsics(options.get("intrinsics"))
    cams, ignored = plan_cameras(log, c, selected, K_flag)
    state_topic = _state_topic(c, selected, options.get("state_topic"))
    pose_topics = add_pose_topics(c, cams, selected, options.get("pose_topic"), options.get("pose_frame"))
    stamps, order = _streams(c, cams, state_topic)
    ref = cams[0].topic
    t0 = int(stamps[ref][0])
    secs = {k: (v - t0) / 1e9 for k, v in stamps.items()}
    tol = options.get("sync_tolerance", options.get("tolerance"))
    tol = float(tol) if tol not in (None, "") else default_tolerance(secs[ref])
    poses = camera_poses(c.tf, cams, stamps, secs, tol, options.get("fixed_frame") or None, pose_topics)
    use_pose = poses.by_camera is not None
    sync = synchronise(ref, secs, tol, extra_drops={"tf": poses.found} if use_pose else None)
    sync.report["topics"] = {cam.name: cam.topic for cam in cams}
    n = sync.keep.size
    pose_arrays = (
        {cam.name: np.stack([poses.by_camera[cam.name][k] for k in sync.keep]) for cam in cams}
        if use_pose and n
        else None
    )
    intrinsics = {cam.name: _intrinsics(c, cam, _camera_stamps(cam, ref, stamps, sync), K_flag) for cam in cams}
    state, state_names = _state(log, c, state_topic, order, sync)
    meta = {
        "bag": str(log.path),
        "storage": log.storage,
        "cameras": {cam.name: _camera_meta(c, cam) for cam in cams},
        "state_topic": state_topic,
        "state_names": state_names,
        "pose": poses.meta,
        "tf_topics": c.tf_topics,
        "ignored_image_topics": ignored,
        "topics": {t: {"type": ty, "messages": c.counts.get(t, 0)} for t, ty in sorted(c.types.items())},
        "sync": sync.report,
    }
    return EpisodePlan(cams, stamps, order, sync.keep, sync.match, pose_arrays, intrinsics, state, sync.report, meta)


def _state_topic(c: LogContents, selected: list[str] | None, option: str | None) -> str | None:
    if option:
        if option not in c.joint_states:
            raise SourceError(f"state topic {option} has no JointState messages")
        return option
    cands = [t for t in c.joint_states if selected is None or t in selected]
    return sorted(cands, key=lambda t: (not t.endswith("joint_states"), t))[0] if cands else None


def _streams(
    c: LogContents, cams: list[Camera], state_topic: str | None
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Per stream (image topics, state topic): its stamps in time order, and the message index of each."""
    stamps: dict[str, np.ndarray] = {}
    order: dict[str, np.ndarray] = {}

    def add_stream(name: str, ns: list[int]) -> None:
        arr = np.asarray(ns, np.int64)
        o = np.argsort(arr, kind="stable")
        stamps[name], order[name] = arr[o], o

    for cam in cams:
        add_stream(cam.topic, c.images[cam.topic].stamps)
        if cam.depth_topic:
            add_stream(cam.depth_topic, c.images[cam.depth_topic].stamps)
    if state_topic:
        add_stream(state_topic, [r.stamp_ns for r in c.joint_states[state_topic]])
    return stamps, order


def _camera_stamps(cam: Camera, ref: str, stamps: dict[str, np.ndarray], sync: SyncPlan) -> np.ndarray:
    return stamps[cam.topic][sync.keep] if cam.topic == ref else stamps[cam.topic][sync.match[cam.topic]]


def _intrinsics(c: LogContents, cam: Camera, cam_stamps: np.ndarray, K_flag: np.ndarray | None) -> np.ndarray:
    """(N, 3, 3): the CameraInfo nearest each frame's image, or the `intrinsics` option."""
    n = cam_stamps.size
    if not cam.info_topic:
        return np.repeat(K_flag[None], n, axis=0)
    infos = c.camera_infos[cam.info_topic]
    info_t = np.asarray([r.stamp_ns or 0 for r in infos], np.int64)
    pick = np.abs(info_t[None, :] - cam_stamps[:, None]).argmin(axis=1) if n else np.zeros(0, int)
    return np.stack([infos[i].K for i in pick]) if n else np.zeros((0, 3, 3))


def _state(
    log: MessageLog, c: LogContents, state_topic: str | None, order: dict[str, np.ndarray], sync: SyncPlan
) -> tuple[np.ndarray | None, list[str]]:
    """(N, D) joint positions matched to the frames (in the first message's joint order) and the joint names."""
    if not state_topic:
        return None, []
    recs = c.joint_states[state_topic]
    names = recs[0].names
    rows = []
    for i in order[state_topic][sync.match[state_topic]]:
        r = recs[i]
        if r.names != names and set(r.names) >= set(names):
            pos = dict(zip(r.names, r.position))
            rows.append(np.asarray([pos[nm] for nm in names], np.float32))
        else:
            rows.append(r.position)
    if rows and len({x.size for x in rows}) != 1:
        raise SourceError(f"{log.path}: topic {state_topic}: JointState vectors change length")
    return (np.stack(rows) if rows else None), names


def _camera_meta(c: LogContents, cam: Camera) -> dict[str, Any]:
    info = c.camera_infos[cam.info_topic][0] if cam.info_topic else None
    return {
        "topic": cam.topic,
        "frame_id": cam.frame_id,
        "encoding": c.images[cam.topic].encoding,
        "depth_topic": cam.depth_topic,
        "depth_encoding": c.images[cam.depth_topic].encoding if cam.depth_topic else None,
        "camera_info_topic": cam.info_topic,
        "intrinsics_from": "CameraInfo" if cam.info_topic else "--intrinsics",
        "distortion": {"model": info.distortion_model, "D": info.D} if info else None,
    }
