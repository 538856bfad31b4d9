"""MCAP files of rendered tabletop frames, written by the real mcap writers (tests).

ROS 2 CDR channels through mcap_ros2's writer, and Foxglove schemas in JSON encoding through mcap's
own writer (bytes fields base64, as Foxglove writes them).
"""

from __future__ import annotations

import base64
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from datasets4d.testing.ros import TABLETOP_JOINTS, MessageBuilder
from datasets4d.util.geometry import matrix_to_quat

T0_NS = 1_700_000_000 * 10**9


def plain(msg: Any) -> Any:
    """A rosbags message as the dicts, lists and bytes mcap_ros2's encoder takes (it refuses numpy arrays)."""
    if isinstance(msg, np.ndarray):
        return msg.tobytes() if msg.dtype == np.uint8 else msg.tolist()
    if hasattr(msg, "__dataclass_fields__"):
        return {k: plain(getattr(msg, k)) for k in msg.__dataclass_fields__ if k != "__msgtype__"}
    if isinstance(msg, list):
        return [plain(x) for x in msg]
    return msg


def write_ros2_mcap(path: Path, frames: list, fps: float = 10.0, t0_ns: int = T0_NS) -> None:
    """ROS 2 CDR channels (tf, image, depth, CameraInfo, JointState) through mcap_ros2's writer."""
    from mcap_ros2.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    mb = MessageBuilder(ts)
    period = int(1e9 / fps)
    with open(path, "wb") as f:
        w = Writer(f)
        schemas = {}

        def put(topic, msg, t):
            name = msg.__msgtype__
            if name not in schemas:  # message definitions from rosbags' store
                schemas[name] = w.register_msgdef(
                    name.replace("/msg/", "/"), ts.generate_msgdef(name, ros_version=2)[0]
                )
            w.write_message(topic, schemas[name], plain(msg), log_time=t + 1000, publish_time=t)

        for i, fr in enumerate(frames):
            t = t0_ns + i * period
            put("/tf", mb.tf_message([mb.transform(fr.pose, t, "world", "cam0_optical_frame")]), t)
            put("/cam0/image_raw", mb.image(fr.rgb, "rgb8", t, "cam0_optical_frame"), t)
            put("/cam0/depth/image_raw", mb.image(fr.depth, "32FC1", t, "cam0_optical_frame"), t)
            put("/cam0/camera_info", mb.camera_info(fr.intrinsics, 64, 48, t, "cam0_optical_frame"), t)
            put("/joint_states", mb.joint_state(TABLETOP_JOINTS, fr.state, t + 2_000_000), t + 2_000_000)
        w.finish()


# ----- Foxglove JSON ---------------------------------------------------------------------------

FOXGLOVE_SCHEMAS = [
    "foxglove.RawImage",
    "foxglove.CompressedImage",
    "foxglove.CameraCalibration",
    "foxglove.FrameTransform",
]


def _stamp(t: int) -> dict[str, int]:
    return {"sec": t // 10**9, "nsec": t % 10**9}


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def _raw_image(t: int, encoding: str, pixels: np.ndarray) -> dict[str, Any]:
    h, w = pixels.shape[:2]
    return {
        "timestamp": _stamp(t),
        "frame_id": "cam0",
        "width": w,
        "height": h,
        "encoding": encoding,
        "step": pixels.nbytes // h,
        "data": _b64(pixels.tobytes()),
    }


def _calibration(t: int, fr: Any) -> dict[str, Any]:
    h, w = fr.rgb.shape[:2]
    return {
        "timestamp": _stamp(t),
        "frame_id": "cam0",
        "width": w,
        "height": h,
        "distortion_model": "plumb_bob",
        "D": [0.0] * 5,
        "K": fr.intrinsics.ravel().tolist(),
        "R": np.eye(3).ravel().tolist(),
        "P": [0.0] * 12,
    }


def _frame_transform(t: int, pose: np.ndarray) -> dict[str, Any]:
    return {
        "timestamp": _stamp(t),
        "parent_frame_id": "world",
        "child_frame_id": "cam0",
        "translation": dict(zip("xyz", pose[:3, 3].tolist())),
        "rotation": dict(zip("xyzw", matrix_to_quat(pose[:3, :3]).tolist())),
    }


def _foxglove_messages(t: int, fr: Any, compressed: bool) -> dict[str, dict[str, Any]]:
    """Topic -> JSON message of one frame."""
    if compressed:
        ok, png = cv2.imencode(".png", cv2.cvtColor(fr.rgb, cv2.COLOR_RGB2BGR))
        image = {"timestamp": _stamp(t), "frame_id": "cam0", "format": "png", "data": _b64(png.tobytes())}
    else:
        image = _raw_image(t, "rgb8", fr.rgb)
    return {
        "/cam0/image": image,
        "/cam0/depth": _raw_image(t, "32FC1", fr.depth.astype("<f4")),
        "/cam0/calibration": _calibration(t, fr),
        "/tf": _frame_transform(t, fr.pose),
    }


def write_foxglove_json(
    path: Path, frames: list, compressed: bool = False, fps: float = 10.0, t0_ns: int = T0_NS
) -> None:
    """Foxglove schemas in JSON encoding through mcap's own writer: image (raw or png), depth, calibration, tf."""
    from mcap.writer import Writer

    period = int(1e9 / fps)
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="datasets4d tests")
        sch = {
            n: w.register_schema(
                name=n, encoding="jsonschema", data=json.dumps({"title": n, "type": "object"}).encode()
            )
            for n in FOXGLOVE_SCHEMAS
        }
        image_schema = "foxglove.CompressedImage" if compressed else "foxglove.RawImage"
        ch = {
            "/cam0/image": w.register_channel("/cam0/image", "json", sch[image_schema]),
            "/cam0/depth": w.register_channel("/cam0/depth", "json", sch["foxglove.RawImage"]),
            "/cam0/calibration": w.register_channel("/cam0/calibration", "json", sch["foxglove.CameraCalibration"]),
            "/tf": w.register_channel("/tf", "json", sch["foxglove.FrameTransform"]),
        }
        for i, fr in enumerate(frames):
            t = t0_ns + i * period
            for topic, obj in _foxglove_messages(t, fr, compressed).items():
                w.add_message(ch[topic], log_time=t + 1000, publish_time=t, data=json.dumps(obj).encode())
        w.finish()
