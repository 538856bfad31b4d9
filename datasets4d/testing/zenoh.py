"""A zenoh test publisher of rendered tabletop frames: ``python -m datasets4d.testing.zenoh publish ...``.

Each frame is published under KEY as `camN/image`, `camN/depth`, `camN/camera_info` (CDR) and
`joint_states`, in CDR (ROS 2 messages typed by the encoding's schema) or as raw frames.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from datasets4d.sources.synthetic.render import render_episode
from datasets4d.sources.zenoh.config import zenoh_config
from datasets4d.sources.zenoh.raw import encode_raw
from datasets4d.testing.ros import TABLETOP_JOINTS, MessageBuilder

#: (key under KEY, payload, CDR type or None for a raw frame)
Sample = tuple[str, bytes, str | None]


def _camera_samples(mb: MessageBuilder, cam: str, f: Any, stamp: int, fmt: str, size: tuple[int, int]) -> list[Sample]:
    frame_id = f"{cam}_optical_frame"
    if fmt == "cdr":
        info = mb.camera_info(f.intrinsics, size[0], size[1], stamp, frame_id)
        return [
            (f"{cam}/image", mb.serialize(mb.image(f.rgb, "rgb8", stamp, frame_id)), "sensor_msgs/msg/Image"),
            (f"{cam}/depth", mb.serialize(mb.image(f.depth, "32FC1", stamp, frame_id)), "sensor_msgs/msg/Image"),
            (f"{cam}/camera_info", mb.serialize(info), "sensor_msgs/msg/CameraInfo"),
        ]
    return [
        (f"{cam}/image", encode_raw("rgb8", f.rgb, stamp), None),
        (f"{cam}/depth", encode_raw("16UC1", f.depth, stamp), None),
    ]


def _state_sample(mb: MessageBuilder, f: Any, stamp: int, fmt: str) -> Sample:
    if fmt == "cdr":
        msg = mb.joint_state(TABLETOP_JOINTS, f.state, stamp)
        return "joint_states", mb.serialize(msg), "sensor_msgs/msg/JointState"
    return "joint_states", encode_raw("state", f.state, stamp), None


def _declare_publishers(session: Any, key: str, cameras: int, fmt: str) -> dict[str, Any]:
    import zenoh

    per_camera = ("image", "depth", "camera_info") if fmt == "cdr" else ("image", "depth")
    keys = [f"cam{c}/{k}" for c in range(cameras) for k in per_camera] + ["joint_states"]
    return {
        k: session.declare_publisher(
            f"{key}/{k}", congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
        )
        for k in keys
    }


def _put(pub: Any, payload: bytes, msgtype: str | None) -> None:
    import zenoh

    enc = zenoh.Encoding.APPLICATION_CDR.with_schema(msgtype) if msgtype else zenoh.Encoding.APPLICATION_OCTET_STREAM
    pub.put(payload, encoding=enc)


def publish(
    key: str,
    config: Any,
    frames: int,
    fps: float,
    width: int,
    height: int,
    seed: int,
    fmt: str,
    cameras: int = 1,
    wait_s: float = 1.0,
    loop: int = 1,
) -> int:
    """Publish rendered tabletop frames (image, depth, camera_info, joint_states) under `key`; returns frames sent."""
    import zenoh
    from rosbags.typesys import Stores, get_typestore

    rendered = [
        list(render_episode(seed + c, num_frames=frames, width=width, height=height, fps=fps).frames)
        for c in range(cameras)
    ]
    mb = MessageBuilder(get_typestore(Stores.ROS2_HUMBLE))
    session = zenoh.open(config)
    pubs = _declare_publishers(session, key, cameras, fmt)
    time.sleep(wait_s)  # give subscribers time to match the publishers
    print(f"publishing {frames * loop} frames on {key}/**", file=sys.stderr, flush=True)
    period = 1.0 / fps
    t0 = time.time_ns()
    start = time.monotonic()
    sent = 0
    for n in range(frames * loop):
        i = n % frames
        stamp = t0 + int(n * period * 1e9)
        samples = [
            s
            for c in range(cameras)
            for s in _camera_samples(mb, f"cam{c}", rendered[c][i], stamp, fmt, (width, height))
        ]
        samples.append(_state_sample(mb, rendered[0][i], stamp, fmt))
        for k, payload, msgtype in samples:
            _put(pubs[k], payload, msgtype)
        sent += 1
        delay = start + (n + 1) * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    time.sleep(0.5)  # let the last samples leave before closing
    session.close()
    return sent


def main(argv: list[str] | None = None) -> int:
    """The `publish` command line."""
    p = argparse.ArgumentParser(
        prog="python -m datasets4d.testing.zenoh", description="zenoh test publisher of rendered tabletop frames"
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("publish")
    s.add_argument("--key", required=True)
    s.add_argument("--connect", action="append")
    s.add_argument("--listen", action="append")
    s.add_argument("--frames", type=int, default=8)
    s.add_argument("--loop", type=int, default=1, help="send the frames this many times")
    s.add_argument("--fps", type=float, default=10.0)
    s.add_argument("--size", default="64x48")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--cameras", type=int, default=1)
    s.add_argument("--format", choices=["cdr", "raw"], default="cdr")
    s.add_argument("--wait", type=float, default=1.0)
    a = p.parse_args(argv)
    w, h = (int(x) for x in a.size.split("x"))
    n = publish(
        a.key, zenoh_config(a.connect, a.listen), a.frames, a.fps, w, h, a.seed, a.format, a.cameras, a.wait, a.loop
    )
    print(f"published {n} frames", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
