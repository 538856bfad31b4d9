"""Video source: the real bedroom.mp4, files of each codec written here with PyAV, VFR, rotation, clips, bad files."""

from __future__ import annotations

import json
import re
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
from conftest import run_d4d

import datasets4d as d4d
from datasets4d.errors import SourceError
from datasets4d.sources.video.probe import probe_video
from datasets4d.sources.video.source import VideoSource
from datasets4d.util.hashing import file_sha256

BEDROOM = Path("video/sam2_bedroom/bedroom.mp4")
LOSSLESS = {"rgb": {"codec": "png", "level": 1}}


def decode_all(path) -> tuple[list[np.ndarray], list[float]]:
    """Plain PyAV decode of a file (the reference the ingested frames must equal)."""
    with av.open(str(path)) as c:
        frames = list(c.decode(video=0))
    return [f.to_ndarray(format="rgb24") for f in frames], [float(f.time) for f in frames]


def write_video(
    path: Path,
    frames: list[np.ndarray],
    codec: str,
    pts_ms: list[int] | None = None,
    rotation: int | None = None,
    options: dict | None = None,
    fps: int = 30,
) -> Path:
    """Encode RGB frames with PyAV (time base 1 ms when explicit pts are given)."""
    with av.open(str(path), "w") as c:
        s = c.add_stream(codec, rate=fps, options=options or {})
        s.width, s.height = frames[0].shape[1], frames[0].shape[0]
        s.pix_fmt = "yuv420p"
        if pts_ms is not None:
            s.time_base = s.codec_context.time_base = Fraction(1, 1000)
        if rotation is not None:
            s.set_display_rotation(rotation)
        for i, img in enumerate(frames):
            f = av.VideoFrame.from_ndarray(img, format="rgb24")
            if pts_ms is not None:
                f.pts, f.time_base = pts_ms[i], Fraction(1, 1000)
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return path


@pytest.fixture(scope="module")
def small_frames(shared_data) -> list[np.ndarray]:
    """The first 12 real bedroom frames at 160x96."""
    frames, _ = decode_all(shared_data / BEDROOM)
    return [cv2.resize(f, (160, 96), interpolation=cv2.INTER_AREA) for f in frames[:12]]


@pytest.fixture(scope="module")
def bedroom_ds(shared_data, tmp_path_factory) -> str:
    path = str(tmp_path_factory.mktemp("video") / "ds")
    res = d4d.ingest([str(shared_data / BEDROOM)], path, progress=False)
    assert res.failures == [] and len(res.added) == 1
    return path


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(255**2 / np.mean((a.astype(float) - b.astype(float)) ** 2)))


def test_bedroom_whole_file(bedroom_ds, shared_data):
    ds = d4d.open_dataset(bedroom_ds)
    ep = ds.episodes()[0]
    assert (ep["num_frames"], ep["fps"], ep["cameras"], ep["widths"], ep["heights"]) == (
        200,
        30.0,
        ["cam0"],
        [960],
        [540],
    )
    assert ep["embodiment"] == "human" and ep["action_dim"] == 0 and ep["state_dim"] == 0
    assert ep["source"] == "video" and ep["source_checksum"] == file_sha256(shared_data / BEDROOM)
    meta = json.loads(ep["meta"])
    assert meta["video"]["codec"] == "h264" and meta["video"]["frames"] == 200 and meta["video"]["rotation"] == 0
    assert meta["cameras"] == {"cam0": "bedroom.mp4 video stream 0"} and meta["converter"].startswith("datasets4d")
    ref, times = decode_all(shared_data / BEDROOM)
    win = ds.read_window(0, "cam0", 0, 200, ["timestamp"])
    np.testing.assert_allclose(win["timestamp"], np.array(times) - times[0])
    win = ds.read_window(0, "cam0", 90, 16, ["rgb"])
    assert psnr(win["rgb"], np.stack(ref[90:106])) > 33  # stored as H.264 crf 23 (the default codec)
    assert d4d.verify(bedroom_ds).ok


def test_reingest_is_noop_unless_forced(bedroom_ds, shared_data):
    res = d4d.ingest([str(shared_data / BEDROOM)], bedroom_ds, progress=False)
    assert res.added == [] and res.skipped_duplicates == 1
    assert len(d4d.open_dataset(bedroom_ds).episodes()) == 1


@pytest.mark.parametrize(
    "codec,suffix,options",
    [
        ("libx264", ".mp4", {}),
        ("libsvtav1", ".mp4", {"preset": "12"}),
        ("libvpx-vp9", ".webm", {"deadline": "realtime", "cpu-used": "8"}),
        ("libx265", ".mkv", {"x265-params": "log-level=none"}),
    ],
)
def test_codecs_decode_exactly(tmp_path, small_frames, codec, suffix, options):
    path = write_video(tmp_path / f"clip{suffix}", small_frames, codec, options=options)
    res = d4d.ingest([str(path)], str(tmp_path / "ds"), columns=LOSSLESS, progress=False)
    assert res.failures == [], res.failures
    ds = d4d.open_dataset(str(tmp_path / "ds"))
    ref, times = decode_all(path)
    win = ds.read_window(0, "cam0", 0, len(ref), ["rgb", "timestamp"])
    assert len(ref) == len(small_frames) == ds.episode_info(0).num_frames
    assert np.array_equal(win["rgb"], np.stack(ref))  # lossless storage: exactly what FFmpeg decodes
    np.testing.assert_allclose(win["timestamp"], np.array(times) - times[0])
    assert psnr(win["rgb"], np.stack(small_frames)) > 28  # and that is the picture that was encoded
    assert json.loads(ds.episodes()[0]["meta"])["video"]["codec"] in {
        "h264",
        "libdav1d",
        "av1",
        "vp9",
        "libvpx-vp9",
        "hevc",
    }


def test_variable_frame_rate_timestamps_come_from_pts(tmp_path, small_frames):
    pts = [0, 33, 50, 120, 121, 400, 433, 700, 1000, 1010, 1500, 2000]
    path = write_video(tmp_path / "vfr.mp4", small_frames, "libx264", pts_ms=pts, options={"bf": "0"})
    d4d.ingest([str(path)], str(tmp_path / "ds"), progress=False)
    ds = d4d.open_dataset(str(tmp_path / "ds"))
    win = ds.read_window(0, "cam0", 0, len(pts), ["timestamp"])
    np.testing.assert_allclose(win["timestamp"], np.array(pts) / 1000.0, atol=1e-6)


def test_rotation_metadata_is_applied(tmp_path, small_frames):
    path = write_video(tmp_path / "rot.mp4", small_frames, "libx264", rotation=90)
    info = probe_video(path)
    assert (info.rotation, info.width, info.height) == (90, 96, 160)
    d4d.ingest([str(path)], str(tmp_path / "ds"), columns=LOSSLESS, progress=False)
    ds = d4d.open_dataset(str(tmp_path / "ds"))
    ep = ds.episodes()[0]
    assert (ep["widths"], ep["heights"]) == ([96], [160])
    got = ds.read_window(0, "cam0", 0, 3, ["rgb"])["rgb"]
    ref, _ = decode_all(path)
    assert np.array_equal(got, np.stack([np.rot90(r) for r in ref[:3]]))
    cap = cv2.VideoCapture(str(path))  # OpenCV's own FFmpeg build auto-rotates: the display the file asks for
    ok, bgr = cap.read()
    cap.release()
    assert ok and bgr.shape == got[0].shape
    assert (
        np.abs(bgr[..., ::-1].astype(int) - got[0]).mean() < 2
    )  # same orientation (colour conversions differ slightly)


def test_clips(bedroom_ds, shared_data, tmp_path):
    path = str(tmp_path / "clips")
    res = d4d.ingest([str(shared_data / BEDROOM)], path, clip_seconds=2.0, progress=False)
    ds = d4d.open_dataset(path)
    eps = ds.episodes()
    assert [e["num_frames"] for e in eps] == [60, 60, 60, 20] and res.frames == 200
    assert len({e["source_checksum"] for e in eps}) == 4 and all(e["name"].startswith("bedroom#clip") for e in eps)
    _, times = decode_all(shared_data / BEDROOM)
    for k, e in enumerate(eps):
        win = ds.read_window(e["episode"], "cam0", 0, e["num_frames"], ["timestamp"])
        np.testing.assert_allclose(win["timestamp"], np.array(times[60 * k : 60 * k + e["num_frames"]]) - times[60 * k])
        assert json.loads(e["meta"])["clip"]["start_s"] == pytest.approx(2.0 * k)
    again = d4d.ingest([str(shared_data / BEDROOM)], path, clip_seconds=2.0, progress=False)
    assert again.added == [] and again.skipped_duplicates == 4


def test_clip_frames_are_the_files_frames(tmp_path, small_frames):
    path = write_video(tmp_path / "c.mp4", small_frames, "libx264", options={"g": "4"})
    ds_path = str(tmp_path / "ds")
    d4d.ingest([str(path)], ds_path, clip_seconds=0.1, columns=LOSSLESS, progress=False)  # 3 frames per clip
    ds = d4d.open_dataset(ds_path)
    ref, _ = decode_all(path)
    got = [ds.read_window(e["episode"], "cam0", 0, e["num_frames"], ["rgb"])["rgb"] for e in ds.episodes()]
    assert [len(g) for g in got] == [3, 3, 3, 3]
    assert np.array_equal(np.concatenate(got), np.stack(ref))
    # a clip skipped as present is not decoded, and the next one still starts at its own frame
    src = VideoSource(str(path), clip_seconds=0.1)
    eps = list_and_consume(src, skip={1})
    assert [len(f) for f in eps] == [3, 0, 3, 3] and np.array_equal(eps[2][0], ref[6])


def list_and_consume(src: VideoSource, skip: set[int]) -> list[list[np.ndarray]]:
    """Iterate a source the way ingest does, leaving the frames of episodes in `skip` unread."""
    out = []
    for i, ep in enumerate(src.episodes()):
        out.append([] if i in skip else [f.rgb["cam0"] for f in ep.frames])
    return out


def test_folder_of_videos(tmp_path, small_frames):
    folder = tmp_path / "videos"
    (folder / "sub").mkdir(parents=True)
    write_video(folder / "a.mp4", small_frames[:5], "libx264")
    write_video(folder / "sub" / "b.mkv", small_frames[5:], "libx264")
    assert VideoSource.can_read(str(folder))
    res = d4d.ingest([str(folder)], str(tmp_path / "ds"), progress=False)
    eps = d4d.open_dataset(str(tmp_path / "ds")).episodes()
    assert res.failures == [] and [(e["name"], e["num_frames"]) for e in eps] == [("a", 5), ("sub/b", 7)]


# ----- bad input -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def bad_files(shared_data, tmp_path_factory, small_frames) -> dict[str, Path]:
    """Truncated and corrupted copies of the real bedroom.mp4, and one good small file."""
    d = tmp_path_factory.mktemp("bad")
    data = (shared_data / BEDROOM).read_bytes()
    out = {"good": write_video(d / "good.mp4", small_frames, "libx264")}
    for name, n in (("cut30", int(len(data) * 0.3)), ("cut2k", 2048)):
        out[name] = d / f"{name}.mp4"
        out[name].write_bytes(data[:n])
    fast = d / "faststart.mp4"  # the same stream with its index first: a cut copy decodes a prefix
    with av.open(str(shared_data / BEDROOM)) as src, av.open(str(fast), "w", options={"movflags": "faststart"}) as dst:
        s_in = src.streams.video[0]
        s_out = dst.add_stream_from_template(s_in)
        for p in src.demux(s_in):
            if p.dts is not None:
                p.stream = s_out
                dst.mux(p)
    out["fast30"] = d / "fast30.mp4"
    out["fast30"].write_bytes(fast.read_bytes()[: int(fast.stat().st_size * 0.3)])
    garbled = bytearray(data)
    garbled[1_000_000:1_020_000] = np.random.default_rng(0).integers(0, 256, 20_000, dtype=np.uint8).tobytes()
    out["garbled"] = d / "garbled.mp4"
    out["garbled"].write_bytes(bytes(garbled))
    return out


@pytest.mark.parametrize(
    "name,expect",
    [
        ("cut30", "cannot read the container"),
        ("cut2k", "cannot read the container"),
        ("fast30", r"frame \d+ .*byte offset \d+"),
        ("garbled", r"frame \d+ .*byte offset \d+"),
    ],
)
def test_bad_file_is_skipped_whole_and_others_ingest(tmp_path, bad_files, name, expect):
    path = str(tmp_path / "ds")
    res = d4d.ingest([str(bad_files[name]), str(bad_files["good"])], path, progress=False)
    assert len(res.failures) == 1 and str(bad_files[name]) in res.failures[0] and re.search(expect, res.failures[0]), (
        res.failures
    )
    assert "\n" not in res.failures[0]
    ds = d4d.open_dataset(path)
    assert [e["name"] for e in ds.episodes()] == ["good"] and ds.num_frames == 12  # nothing of the bad file
    assert d4d.verify(path).ok


def test_truncated_message_names_frame_and_offset(bad_files):
    src = VideoSource(str(bad_files["fast30"]))
    ep = next(src.episodes())
    with pytest.raises(SourceError, match=r"fast30\.mp4: .*frame \d+ .*byte offset \d+ of \d+"):
        for _ in ep.frames:
            pass


def test_cli_skips_bad_file_or_fails_with_strict(tmp_path, bad_files):
    ds = str(tmp_path / "ds")
    p = run_d4d("ingest", str(bad_files["cut30"]), str(bad_files["good"]), "--into", ds)
    assert p.returncode == 0 and "ingested 1 episode(s), 12 frames" in p.stdout
    assert p.stderr.count("skipped:") == 1 and "cut30.mp4" in p.stderr and "Traceback" not in p.stderr
    p = run_d4d(
        "ingest", str(bad_files["fast30"]), str(bad_files["good"]), "--into", str(tmp_path / "strict"), "--strict"
    )
    assert (
        p.returncode == 1
        and p.stderr.startswith("d4d: error: ")
        and "fast30.mp4" in p.stderr
        and "Traceback" not in p.stderr
    )


def test_clip_after_a_long_skip_seeks(shared_data):
    """Clips skipped as present are not decoded; a clip more than a few seconds ahead is reached by seeking."""
    ref, _ = decode_all(shared_data / BEDROOM)
    src = VideoSource(str(shared_data / BEDROOM), clip_seconds=1.0)
    got = list_and_consume(src, skip={1, 2, 3, 4, 5})
    assert [len(g) for g in got] == [30, 0, 0, 0, 0, 0, 20]
    assert np.array_equal(np.stack(got[0]), np.stack(ref[:30]))
    assert np.array_equal(np.stack(got[6]), np.stack(ref[180:]))
