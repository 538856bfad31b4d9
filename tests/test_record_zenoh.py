"""`d4d record zenoh/KEY`: a real publisher process sends rendered tabletop frames to a real recorder process.

They talk over zenoh on 127.0.0.1 (no multicast scouting); the recorded dataset must hold what was
sent. One test stops the recorder with SIGINT and checks that what arrived was committed.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import datasets4d as d4d
from datasets4d.sources.synthetic.render import render_episode
from datasets4d.sources.zenoh.config import zenoh_config
from datasets4d.sources.zenoh.raw import RAW_HEADER, decode_raw, encode_raw
from datasets4d.sources.zenoh.recorder import ZenohRecorder

ROOT = Path(__file__).resolve().parents[1]
D4D = [sys.executable, "-m", "datasets4d.cli"]
PUBLISH = [sys.executable, "-m", "datasets4d.testing.zenoh", "publish"]
FRAMES, FPS = 8, 10.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def rendered():
    return list(render_episode(0, num_frames=FRAMES, width=64, height=48, fps=FPS).frames)


def start_recorder(ds: Path, port: int, *extra: str) -> subprocess.Popen:
    proc = subprocess.Popen(
        [
            *D4D,
            "record",
            "zenoh/test/robot",
            "--into",
            str(ds),
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--rgb-codec",
            "png",
            "--json",
            *extra,
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    line = proc.stderr.readline()  # "recording test/robot/** into ..." once subscribed
    assert line.startswith("recording test/robot/**"), line + proc.stderr.read()
    return proc


def publisher(port: int, fmt: str, loop: int = 1) -> subprocess.Popen:
    return subprocess.Popen(
        [
            *PUBLISH,
            "--key",
            "test/robot",
            "--connect",
            f"tcp/127.0.0.1:{port}",
            "--frames",
            str(FRAMES),
            "--fps",
            str(FPS),
            "--format",
            fmt,
            "--loop",
            str(loop),
            "--wait",
            "0.7",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_record_cdr_for_a_duration(tmp_path, rendered):
    port = free_port()
    rec = start_recorder(tmp_path / "ds", port, "--duration", "7")
    pub = publisher(port, "cdr")
    assert pub.wait(timeout=60) == 0, pub.stderr.read()
    out, err = rec.communicate(timeout=60)
    assert rec.returncode == 0, err
    report = json.loads(out)
    assert report["frames"] == FRAMES and report["episodes"] == [{"episode": 0, "frames": FRAMES}]
    for key in ("cam0/image", "cam0/depth", "cam0/camera_info", "joint_states"):
        assert report["streams"][key]["received"] == FRAMES and report["streams"][key]["dropped_buffer_full"] == 0
    ds = d4d.open_dataset(str(tmp_path / "ds"))
    ep = ds.episodes()[0]
    assert (
        ep["source"] == "zenoh"
        and ep["cameras"] == ["cam0"]
        and ep["num_frames"] == FRAMES
        and ep["fps"] == pytest.approx(FPS)
    )
    meta = json.loads(ep["meta"])
    assert meta["cameras"]["cam0"]["image_key"] == "test/robot/cam0/image" and meta["recording"]["frames"] == FRAMES
    w = ds.read_window(0, "cam0", 0, FRAMES, ["rgb", "depth", "intrinsics", "state", "timestamp"])
    assert all(np.array_equal(w["rgb"][i], f.rgb) for i, f in enumerate(rendered))
    assert np.abs(w["depth"] - np.stack([f.depth for f in rendered])).max() <= 0.0005 + 1e-6  # 32FC1 -> depth16
    assert np.allclose(w["intrinsics"], rendered[0].intrinsics, atol=1e-5)
    assert np.array_equal(w["state"], np.stack([f.state for f in rendered]))
    assert np.allclose(w["timestamp"], np.arange(FRAMES) / FPS, atol=1e-6)
    assert d4d.verify(str(tmp_path / "ds"), full=True).ok


def test_record_raw_frames_stops_on_sigint(tmp_path, rendered):
    port = free_port()
    rec = start_recorder(tmp_path / "ds", port)
    pub = publisher(port, "raw", loop=50)  # keeps publishing until killed
    try:
        line = pub.stderr.readline()  # "publishing ..." once its publishers are declared and matched
        assert line.startswith("publishing"), line + pub.stderr.read()
        time.sleep(1.5)  # about 15 frames
        rec.send_signal(signal.SIGINT)
        out, err = rec.communicate(timeout=60)
    finally:
        pub.kill()
        pub.wait()
    assert rec.returncode == 0, err
    assert "stopping; committing what arrived" in err
    report = json.loads(out)
    n = report["frames"]
    assert n >= 3 and report["episodes"] == [{"episode": 0, "frames": n}]
    assert d4d.verify(str(tmp_path / "ds"), full=True).ok
    ds = d4d.open_dataset(str(tmp_path / "ds"))
    w = ds.read_window(0, "cam0", 0, n, ["rgb", "depth", "state", "intrinsics"])
    first = next(i for i, f in enumerate(rendered) if np.array_equal(f.rgb, w["rgb"][0]))
    for j in range(n):  # frames in order, none lost: frame j is rendered frame (first + j) mod 8
        f = rendered[(first + j) % FRAMES]
        assert np.array_equal(w["rgb"][j], f.rgb) and np.array_equal(w["state"][j], f.state)
        assert np.abs(w["depth"][j] - np.rint(f.depth * 1000) / 1000).max() <= 1e-6  # raw 16UC1 millimetres
    assert np.isnan(w["intrinsics"]).all()  # raw frames carry no calibration and none was given


def test_raw_header_round_trip():
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    payload = encode_raw("rgb8", rgb, 123456789)
    assert payload[:4] == b"D4DF" and len(payload) == RAW_HEADER.size + rgb.nbytes
    kind, stamp, arr = decode_raw(payload)
    assert (kind, stamp) == ("rgb8", 123456789) and np.array_equal(arr, rgb)
    kind, _, depth = decode_raw(encode_raw("32FC1", np.array([[1.5, 0.0]], np.float32), 0))
    assert kind == "32FC1" and np.array_equal(depth, [[1.5, 0.0]])
    assert np.array_equal(decode_raw(encode_raw("state", np.array([1, 2, 3.5]), 0))[2], [1, 2, 3.5])


def publish_to(rec: ZenohRecorder, port: int, images: list[np.ndarray], read):
    """Start `rec`, publish `images` to it, stop it and return `read(rec)`; closes both sessions.

    The images (10 fps stamps) go to its KEY/cam0/image from a zenoh session of this process
    connected to `port`; it is stopped once all arrived.
    """
    import zenoh

    rec.start()
    pub_session = zenoh.open(zenoh_config(connect=[f"tcp/127.0.0.1:{port}"]))
    try:
        pub = pub_session.declare_publisher(f"{rec.key}/cam0/image", congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.7)
        for i, img in enumerate(images):
            pub.put(encode_raw("rgb8", img, 10**9 + i * 100_000_000))
        deadline = time.monotonic() + 10
        while rec.stats["cam0/image"].received < len(images) and time.monotonic() < deadline:
            time.sleep(0.05)
        rec.stop()
        return read(rec)
    finally:
        pub_session.close()
        rec.close()


def test_full_buffer_drops_oldest_and_counts(rendered):
    """In one process, a real zenoh publisher and recorder; a full buffer drops its oldest sample.

    The recorder does not drain while 10 frames arrive, so a 3-sample buffer keeps the newest 3 and
    counts 7 drops.
    """
    port = free_port()
    rec = ZenohRecorder("test/buf", zenoh_config(listen=[f"tcp/127.0.0.1:{port}"]), buffer=3, settle_s=0.0)
    frames = publish_to(rec, port, [rendered[i % FRAMES].rgb for i in range(10)], lambda r: list(r.frames()))
    assert rec.stats["cam0/image"].received == 10 and rec.stats["cam0/image"].dropped_buffer_full == 7
    assert [f.timestamp for f in frames] == pytest.approx([0.0, 0.1, 0.2])
    assert all(np.array_equal(f.rgb["cam0"], rendered[i % FRAMES].rgb) for f, i in zip(frames, (7, 8, 9)))


def test_record_bad_source_and_nothing_heard(tmp_path):
    from datasets4d.cli.main import main

    assert main(["record", "ros/foo", "--into", str(tmp_path / "ds")]) == 1
    port = free_port()
    proc = subprocess.run(
        [
            *D4D,
            "record",
            "zenoh/nobody",
            "--into",
            str(tmp_path / "ds"),
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--duration",
            "1",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 1
    assert "d4d: error: zenoh/nobody: nothing recorded: no message arrived on nobody/**" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_episode_seconds_cuts_the_recording(rendered):
    """--episode-seconds 0.35 at 10 fps: frames 0-3 form the first episode, 4-7 the second."""
    port = free_port()
    rec = ZenohRecorder("test/cut", zenoh_config(listen=[f"tcp/127.0.0.1:{port}"]), settle_s=0.0, episode_seconds=0.35)
    episodes = publish_to(
        rec, port, [r.rgb for r in rendered], lambda r: [[f.timestamp for f in ep.frames] for ep in r.episodes()]
    )
    assert episodes == [pytest.approx([0.0, 0.1, 0.2, 0.3])] * 2
