"""Cameras of a log: colour image topics with their depth and CameraInfo topics.

The cameras are the colour image topics, sorted by name (the first is the sync reference). A depth
topic belongs to the camera with the same `frame_id`; CameraInfo is found in the camera's namespace
(or by `frame_id`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from datasets4d.errors import SourceError
from datasets4d.sources.ros.log import MessageLog
from datasets4d.sources.ros.scan import LogContents

#: image_transport sub-topics: "/cam0/image_raw/compressed" is the image "/cam0/image_raw".
TRANSPORTS = ("compressed", "compressedDepth", "theora", "zstd")


@dataclass
class Camera:
    """A camera: its name, colour topic and frame, and its depth and CameraInfo topics."""

    name: str
    topic: str
    frame_id: str
    depth_topic: str | None = None
    info_topic: str | None = None


def base_topic(topic: str) -> str:
    """The image topic without its image_transport suffix."""
    head, _, last = topic.rstrip("/").rpartition("/")
    return head if last in TRANSPORTS and head else topic


def camera_name(topic: str) -> str:
    """A camera name from its topic: the namespace.

    "/cam0/image_raw/compressed" -> "cam0", "/camera/color/image_raw" -> "camera_color".
    """
    base = base_topic(topic).strip("/")
    ns = os.path.dirname(base)
    return (ns or base).replace("/", "_") or "cam0"


def namespace(topic: str) -> str:
    """The namespace of an image's base topic (where its CameraInfo lives)."""
    return os.path.dirname(base_topic(topic).rstrip("/"))


def plan_cameras(
    log: MessageLog, c: LogContents, selected: list[str] | None, intrinsics: np.ndarray | None
) -> tuple[list[Camera], list[str]]:
    """Colour cameras with their depth and CameraInfo topics; the list of image topics not used."""
    colour = sorted(t for t, img in c.images.items() if not img.is_depth and (selected is None or t in selected))
    if not colour:
        listing = ", ".join(f"{t} ({ty})" for t, ty in sorted(c.types.items())) or "none"
        chosen = f" among the selected topics ({', '.join(selected)})" if selected is not None else ""
        raise SourceError(f"no image topic in {log.path}{chosen}; topics: {listing}")
    depth = [t for t, img in c.images.items() if img.is_depth and (selected is None or t in selected)]
    cams = _named_cameras(c, colour)
    used = set(colour)
    for cam in cams:
        same_frame = [d for d in depth if c.images[d].frame_id == cam.frame_id and d not in used]
        same_frame.sort(key=lambda d, cam=cam: (namespace(d) != namespace(cam.topic), d))
        if same_frame:
            cam.depth_topic = same_frame[0]
            used.add(cam.depth_topic)
        cam.info_topic = _camera_info_topic(log, c, cam, selected, intrinsics)
        if cam.info_topic:
            used.add(cam.info_topic)
            _check_info_size(log, c, cam)
    return cams, sorted(t for t in c.images if t not in used)


def _named_cameras(c: LogContents, colour: list[str]) -> list[Camera]:
    cams: list[Camera] = []
    names: set[str] = set()
    for t in colour:
        name = camera_name(t)
        while name in names:
            name += "_"
        names.add(name)
        cams.append(Camera(name, t, c.images[t].frame_id))
    return cams


def _camera_info_topic(
    log: MessageLog, c: LogContents, cam: Camera, selected: list[str] | None, intrinsics: np.ndarray | None
) -> str | None:
    infos = [i for i in c.camera_infos if selected is None or i in selected]
    by_ns = [i for i in infos if namespace(i) == namespace(cam.topic)]
    by_frame = [i for i in infos if c.camera_infos[i][0].frame_id == cam.frame_id]
    if by_ns or by_frame:
        return sorted(by_ns or by_frame)[0]
    if intrinsics is None:
        raise SourceError(
            f"{log.path}: camera topic {cam.topic} has no CameraInfo (none in {namespace(cam.topic) or '/'} "
            f"or with frame_id {cam.frame_id!r}); pass --intrinsics fx,fy,cx,cy to use it anyway"
        )
    return None


def _check_info_size(log: MessageLog, c: LogContents, cam: Camera) -> None:
    info = c.camera_infos[cam.info_topic][0]
    w, h = c.images[cam.topic].size
    if info.width and info.height and (info.width, info.height) != (w, h):
        raise SourceError(
            f"{log.path}: CameraInfo {cam.info_topic} is {info.width}x{info.height} "
            f"but images on {cam.topic} are {w}x{h}"
        )
