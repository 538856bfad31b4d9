"""One episode per log, read in two passes.

The first pass reads every message except image pixels (timestamps, CameraInfo, JointState, tf,
poses), picks the topics and plans the synchronisation; the second decodes images and yields
frames in the plan's order, so memory stays bounded by the time skew between topics.
"""

from __future__ import annotations

import sys
from concurrent.futures import Future
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from datasets4d.errors import SourceError
from datasets4d.format.records import EpisodeData, FrameData
from datasets4d.sources.ros.log import MessageLog, decode_image, read_messages
from datasets4d.sources.ros.plan import EpisodePlan, plan_episode
from datasets4d.sources.ros.scan import scan_log
from datasets4d.sources.ros.sync import format_sync_report

CONVERTER = "rosbag 1.0"

#: (camera, "rgb" | "depth") -> (topic, message index): the images of one frame.
FrameParts = dict[tuple[str, str], tuple[str, int]]


def _frame_parts(plan: EpisodePlan) -> list[FrameParts]:
    ref = plan.cameras[0].topic
    parts = []
    for k in range(plan.keep.size):
        p = {}
        for cam in plan.cameras:
            pos = plan.keep[k] if cam.topic == ref else plan.match[cam.topic][k]
            p[(cam.name, "rgb")] = (cam.topic, int(plan.order[cam.topic][pos]))
            if cam.depth_topic:
                depth_pos = plan.match[cam.depth_topic][k]
                p[(cam.name, "depth")] = (cam.depth_topic, int(plan.order[cam.depth_topic][depth_pos]))
        parts.append(p)
    return parts


def _frame(plan: EpisodePlan, k: int, parts: FrameParts, images: dict[tuple[str, int], np.ndarray]) -> FrameData:
    ref = plan.stamps[plan.cameras[0].topic]
    rgb, depth = {}, {}
    for (cam, kind), key in parts.items():
        (rgb if kind == "rgb" else depth)[cam] = images[key]
    return FrameData(
        timestamp=float(ref[plan.keep[k]] - ref[plan.keep[0]]) / 1e9,
        rgb=rgb,
        depth=depth or None,
        intrinsics={cam.name: plan.intrinsics[cam.name][k] for cam in plan.cameras},
        pose={cam.name: plan.poses[cam.name][k] for cam in plan.cameras} if plan.poses else None,
        state=None if plan.state is None else plan.state[k],
    )


def iter_frames(log: MessageLog, plan: EpisodePlan) -> Iterator[FrameData]:
    """Decode the planned images (second pass) and yield synchronized frames in time order; closes the log."""
    n = plan.keep.size
    parts = _frame_parts(plan)
    last_use = {key: k for k, p in enumerate(parts) for key in p.values()}  # (topic, message index) -> last frame
    cache: dict[tuple[str, int], np.ndarray] = {}
    nxt = 0
    try:
        for topic, i, log_ns, rec in read_messages(log, {topic for topic, _ in last_use}):
            if (topic, i) not in last_use:
                continue
            cache[(topic, i)] = decode_image(log, topic, i, log_ns, rec)
            while nxt < n and all(key in cache for key in parts[nxt].values()):
                yield _frame(plan, nxt, parts[nxt], cache)
                for key in parts[nxt].values():
                    if last_use[key] <= nxt:
                        cache.pop(key, None)
                nxt += 1
        if nxt < n:
            raise SourceError(
                f"{log.path}: {n - nxt} planned frame(s) missing in the second read (the bag changed while reading?)"
            )
    finally:
        log.close()


def _plan(log: MessageLog, options: dict[str, Any]) -> EpisodePlan:
    types = log.topics()
    if not any(log.role(ty) == "image" for ty in types.values()):  # say so before reading the whole log
        listing = ", ".join(f"{t} ({ty})" for t, ty in sorted(types.items())) or "none"
        raise SourceError(f"no image topic in {log.path}; topics: {listing}")
    return plan_episode(log, scan_log(log), options)


def build_episode(log: MessageLog, source: str, uri: str, checksum: Future, options: dict[str, Any]) -> EpisodeData:
    """Scan a log, plan its episode and return it with a lazy frame iterator (closes the log when done).

    `checksum` is the file's checksum being computed on another thread while the log is scanned.
    """
    try:
        plan = _plan(log, options)
        source_checksum = checksum.result()
    except BaseException:
        log.close()
        raise
    if plan.keep.size == 0:
        log.close()
        raise SourceError(f"{log.path}: no frame left after synchronisation ({format_sync_report(plan.report)})")
    if options.get("report", True):
        from tqdm import tqdm

        tqdm.write(f"{log.path}: {format_sync_report(plan.report)}", file=sys.stderr)
    ref = plan.stamps[plan.cameras[0].topic][plan.keep]
    fps = (1e9 / float(np.median(np.diff(ref)))) if ref.size > 1 else 1.0
    return EpisodeData(
        name=Path(log.path).stem if Path(log.path).is_file() else Path(log.path).name,
        cameras=[cam.name for cam in plan.cameras],
        frames=iter_frames(log, plan),
        fps=round(fps, 6),
        source=source,
        source_uri=uri,
        source_checksum=source_checksum,
        embodiment=options.get("embodiment") or "robot",
        robot_type=options.get("robot_type") or "",
        task=options.get("task") or "",
        meta={"converter": CONVERTER, **plan.meta},
    )
