"""Real bags of the synthetic tabletop scenes (tests, demos, benchmarks), written with the rosbags writer."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from datasets4d.testing.ros import TABLETOP_JOINTS, MessageBuilder, encode_compressed_depth
from datasets4d.util.geometry import quat_to_matrix

#: (log time ns, topic, message): what a bag is written from, sorted by time.
Message = tuple[int, str, Any]


def _static_mount(i: int) -> np.ndarray:
    """A fixed link <- optical-frame mount per camera (so poses go through a two-hop tf chain)."""
    T = np.eye(4)
    a = 0.3 + 0.2 * i
    T[:3, :3] = quat_to_matrix(0.0, 0.0, np.sin(a / 2), np.cos(a / 2))
    T[:3, 3] = [0.05 + 0.01 * i, -0.02, 0.1]
    return T


def _colour_message(mb: MessageBuilder, cam: str, rgb: np.ndarray, enc: str, t: int, frame_id: str) -> Message:
    if enc in ("jpeg", "png"):
        ok, data = cv2.imencode("." + enc, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        msg = mb.compressed_image(f"rgb8; {enc} compressed bgr8", data.tobytes(), t, frame_id)
        return t + 1_000_000, f"/{cam}/image_raw/compressed", msg
    return t + 1_000_000, f"/{cam}/image_raw", mb.image(rgb, enc, t, frame_id)


def _depth_message(
    mb: MessageBuilder, cam: str, depth: np.ndarray, denc: str | None, t: int, frame_id: str
) -> Message | None:
    if denc and denc.startswith("compressedDepth/"):
        fmt, data = encode_compressed_depth(depth, denc.split("/")[1])
        return t + 1_000_000, f"/{cam}/depth/image_raw/compressedDepth", mb.compressed_image(fmt, data, t, frame_id)
    if denc:
        return t + 1_000_000, f"/{cam}/depth/image_raw", mb.image(depth, denc, t, frame_id)
    return None


def _camera_messages(
    mb: MessageBuilder, cam: str, mount: np.ndarray, frames: list, times: list[int], opts: dict[str, Any]
) -> tuple[list[Message], list[int]]:
    """A camera's tf, CameraInfo, image and depth messages (in that order per frame), and its image stamps."""
    frame_id, link = f"{cam}_optical_frame", f"{cam}_link"
    msgs: list[Message] = []
    stamps: list[int] = []
    for i, (f, t) in enumerate(zip(frames, times)):
        msgs.append(
            (t + 500_000, "/tf", mb.tf_message([mb.transform(f.pose @ np.linalg.inv(mount), t, "world", link)]))
        )
        if opts["camera_info"]:
            info = mb.camera_info(f.intrinsics, f.rgb.shape[1], f.rgb.shape[0], t, frame_id)
            msgs.append((t + 1_000_000, f"/{cam}/camera_info", info))
        if i in opts["drop"]:
            continue
        stamps.append(t)
        msgs.append(_colour_message(mb, cam, f.rgb, opts["encoding"], t, frame_id))
        depth = _depth_message(mb, cam, f.depth, opts["depth_encoding"], t, frame_id)
        if depth is not None:
            msgs.append(depth)
    return msgs, stamps


def _joint_state_messages(mb: MessageBuilder, frames: list, t0_ns: int, period: int) -> list[Message]:
    """The gripper state 4 ms after each frame, plus one message between frames (which sync leaves unused)."""
    msgs: list[Message] = []
    for i, f in enumerate(frames):
        t = t0_ns + i * period + 4_000_000
        msgs.append((t, "/joint_states", mb.joint_state(TABLETOP_JOINTS, f.state, t)))
        half = t + period // 2
        msgs.append((half, "/joint_states", mb.joint_state(TABLETOP_JOINTS, f.state + 100.0, half)))
    return msgs


def write_tabletop_bag(
    path: str,
    storage: str,
    cameras: dict[str, list],
    fps: float,
    encodings: dict[str, str] | None = None,
    depth_encodings: dict[str, str | None] | None = None,
    camera_info: bool | set[str] = True,
    joint_states: bool = True,
    drop: dict[str, list[int]] | None = None,
    offsets_ms: dict[str, float] | None = None,
    t0_ns: int = 1_700_000_000 * 10**9,
    compress: bool = False,
) -> dict[str, Any]:
    """Write rendered tabletop frames as a real bag with the rosbags writer.

    storage: "ros1" (.bag), "sqlite3" or "mcap" (ROS 2 bag folders). cameras: name ->
    TabletopFrames (see tabletop.render_episode). Colour encodings: rgb8, bgr8, rgba8,
    mono8, jpeg, png, or any other string (the RGB bytes written under that name); depth:
    16UC1, 32FC1, compressedDepth/16UC1, compressedDepth/32FC1 or None. Each camera gets
    CameraInfo, a tf chain world <- NAME_link (dynamic, at its image stamps) <- NAME_optical_frame
    (static); /joint_states carries the gripper state 4 ms after each frame plus one extra
    message between frames (which sync leaves unused). `drop` leaves out image messages by
    frame index; `offsets_ms` shifts a camera's stamps. Returns the topics and stamps written.
    """
    from rosbags.typesys import Stores, get_typestore

    mb = MessageBuilder(get_typestore(Stores.ROS1_NOETIC if storage == "ros1" else Stores.ROS2_HUMBLE))
    names = list(cameras)
    encodings = {c: "rgb8" for c in names} | (encodings or {})
    depth_encodings = {c: ("32FC1" if i == 0 else "16UC1") for i, c in enumerate(names)} | (depth_encodings or {})
    offsets_ms = {c: (0.0 if i == 0 else 3.0) for i, c in enumerate(names)} | (offsets_ms or {})
    period = int(round(1e9 / fps))
    msgs: list[Message] = []
    static = []
    stamps: dict[str, list[int]] = {}
    for ci, cam in enumerate(names):
        mount = _static_mount(ci)
        static.append(mb.transform(mount, t0_ns, f"{cam}_link", f"{cam}_optical_frame"))
        times = [t0_ns + i * period + int(offsets_ms[cam] * 1e6) for i in range(len(cameras[cam]))]
        opts = {
            "camera_info": camera_info is True or bool(camera_info and cam in camera_info),
            "drop": (drop or {}).get(cam, []),
            "encoding": encodings[cam],
            "depth_encoding": depth_encodings[cam],
        }
        cam_msgs, stamps[cam] = _camera_messages(mb, cam, mount, cameras[cam], times, opts)
        msgs += cam_msgs
    if joint_states:
        msgs += _joint_state_messages(mb, cameras[names[0]], t0_ns, period)
    msgs.append((t0_ns, "/tf_static", mb.tf_message(static)))
    msgs.sort(key=lambda m: m[0])
    _write_bag(path, storage, mb, msgs, compress)
    return {"stamps": stamps, "topics": sorted({m[1] for m in msgs}), "messages": len(msgs)}


def _write_bag(path: str, storage: str, mb: MessageBuilder, msgs: list[Message], compress: bool) -> None:
    if storage == "ros1":
        from rosbags.rosbag1 import Writer as Writer1

        writer = Writer1(path)
        if compress:
            writer.set_compression(Writer1.CompressionFormat.LZ4)
    else:
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2

        plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
        writer = Writer2(path, version=9, storage_plugin=plugin)
    conns: dict[str, Any] = {}
    with writer:
        for t, topic, msg in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msg.__msgtype__, typestore=mb.ts)
            writer.write(conns[topic], t, mb.serialize(msg))
