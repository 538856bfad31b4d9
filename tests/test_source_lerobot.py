"""LeRobot source: the real v3.0 novideo dataset, datasets written by the real lerobot library, a v2.1 layout."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import av
import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import datasets4d as d4d
from datasets4d.sources.lerobot.source import LeRobotSource

NOVIDEO = Path("lerobot/so101_v30_novideo")
BEDROOM = Path("video/sam2_bedroom/bedroom.mp4")
LOSSLESS = {"rgb": {"codec": "png", "level": 1}}
LENGTHS = [7, 5, 9]
SIZES = {"cam": (96, 64), "wrist": (64, 48)}  # (width, height)


@pytest.fixture(scope="module")
def real_frames(shared_data) -> dict[str, list[np.ndarray]]:
    """Real bedroom frames resized for the two cameras (so the codecs see real content)."""
    with av.open(str(shared_data / BEDROOM)) as c:
        frames = [f.to_ndarray(format="rgb24") for _, f in zip(range(sum(LENGTHS)), c.decode(video=0))]
    return {cam: [cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in frames] for cam, size in SIZES.items()}


def state_of(g: int) -> np.ndarray:
    return np.array([g * 0.5, -g, np.sin(g)], np.float32)


def action_of(g: int) -> np.ndarray:
    return np.array([np.cos(g), g / 7.0], np.float32)


def test_real_v30_without_videos_ingests_its_tabular_part(shared_data, tmp_path, caplog):
    root = shared_data / NOVIDEO
    res = d4d.ingest([str(root)], str(tmp_path / "ds"), progress=False)
    assert res.failures == [] and len(res.added) == 4 and res.frames == 1492
    assert "no video file of camera(s) observation.images.front, observation.images.top" in caplog.text
    ds = d4d.open_dataset(str(tmp_path / "ds"))
    table = pq.read_table(root / "data" / "chunk-000" / "file-000.parquet")
    state = np.array(table["observation.state"].to_pylist(), np.float32)
    action = np.array(table["action"].to_pylist(), np.float32)
    episode_index = np.array(table["episode_index"].to_pylist())
    for e in ds.episodes():
        assert e["cameras"] == ["none"] and (e["widths"], e["heights"]) == ([1], [1])
        assert e["fps"] == 30.0 and e["embodiment"] == "robot" and e["robot_type"] == "so101_follower"
        assert e["task"] == "Pick the orange cube and place it in the box" and e["state_dim"] == 6 == e["action_dim"]
        meta = json.loads(e["meta"])
        assert meta["placeholder_camera"] == "none" and meta["absent_cameras"] == ["front", "top"]
        assert meta["state_names"][0] == "shoulder_pan.pos" and meta["lerobot"]["codebase_version"] == "v3.0"
        rows = episode_index == meta["lerobot"]["episode_index"]
        win = ds.read_window(e["episode"], "none", 0, e["num_frames"], ["state", "action", "timestamp", "rgb"])
        assert np.array_equal(win["state"], state[rows]) and np.array_equal(win["action"], action[rows])
        np.testing.assert_allclose(win["timestamp"], np.arange(e["num_frames"]) / 30, atol=1e-5)
        assert not win["rgb"].any()
    assert [e["num_frames"] for e in ds.episodes()] == [373, 374, 372, 373]
    again = d4d.ingest([str(root)], str(tmp_path / "ds"), progress=False)
    assert again.added == [] and again.skipped_duplicates == 4


# ----- datasets written by the real lerobot library -------------------------------------------


def write_with_lerobot(root: Path, frames: dict, use_videos: bool, vcodec: str = "libsvtav1") -> None:
    from datasets4d.util.compat import import_lerobot_dataset

    LeRobotDataset = import_lerobot_dataset()
    kind = "video" if use_videos else "image"
    features = {
        f"observation.images.{cam}": {"dtype": kind, "shape": (h, w, 3), "names": ["height", "width", "channels"]}
        for cam, (w, h) in SIZES.items()
    }
    features["observation.state"] = {"dtype": "float32", "shape": (3,), "names": ["a", "b", "c"]}
    features["action"] = {"dtype": "float32", "shape": (2,), "names": ["x", "y"]}
    ds = LeRobotDataset.create(
        "local/interop",
        fps=10,
        root=root,
        features=features,
        use_videos=use_videos,
        robot_type="toy_arm",
        vcodec=vcodec,
    )
    g = 0
    for e, n in enumerate(LENGTHS):
        for _ in range(n):
            ds.add_frame(
                {
                    **{f"observation.images.{c}": frames[c][g] for c in SIZES},
                    "observation.state": state_of(g),
                    "action": action_of(g),
                    "task": f"task {e % 2}",
                }
            )
            g += 1
        ds.save_episode()
    ds.finalize()


@pytest.fixture(scope="module")
def lerobot_roots(real_frames, tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("lerobot")
    roots = {"av1": base / "av1", "h264": base / "h264", "images": base / "images"}
    write_with_lerobot(roots["av1"], real_frames, use_videos=True)
    write_with_lerobot(roots["h264"], real_frames, use_videos=True, vcodec="h264")
    write_with_lerobot(roots["images"], real_frames, use_videos=False)
    return roots


def lerobot_reference(root: Path) -> list[dict]:
    """What LeRobotDataset itself returns for every frame, converted to uint8 HWC."""
    from datasets4d.util.compat import import_lerobot_dataset

    ds = import_lerobot_dataset()("local/interop", root=root)
    out = []
    for i in range(len(ds)):
        item = ds[i]
        out.append(
            {
                **{
                    c: (item[f"observation.images.{c}"].numpy() * 255).round().astype(np.uint8).transpose(1, 2, 0)
                    for c in SIZES
                },
                "state": item["observation.state"].numpy(),
                "action": item["action"].numpy(),
                "episode": int(item["episode_index"]),
                "task": item["task"],
            }
        )
    return out


@pytest.mark.parametrize("kind", ["av1", "h264", "images"])
def test_lerobot_written_dataset_ingests_frame_exact(lerobot_roots, real_frames, tmp_path, kind):
    root = lerobot_roots[kind]
    res = d4d.ingest([str(root)], str(tmp_path / "ds"), columns=LOSSLESS, progress=False)
    assert res.failures == [] and len(res.added) == 3 and res.frames == sum(LENGTHS)
    ds = d4d.open_dataset(str(tmp_path / "ds"))
    ref = lerobot_reference(root)
    assert len(ref) == sum(LENGTHS)
    g = 0
    for e, n in zip(ds.episodes(), LENGTHS):
        assert e["num_frames"] == n and e["cameras"] == ["cam", "wrist"] and e["fps"] == 10.0
        assert e["task"] == f"task {e['episode'] % 2}" == ref[g]["task"] and e["robot_type"] == "toy_arm"
        for cam in SIZES:
            win = ds.read_window(e["episode"], cam, 0, n, ["rgb", "state", "action"])
            theirs = np.stack([ref[g + i][cam] for i in range(n)])
            assert np.array_equal(win["rgb"], theirs), (
                kind,
                e["episode"],
                cam,
                np.abs(win["rgb"].astype(int) - theirs).max(),
            )
            assert np.array_equal(win["state"], np.stack([ref[g + i]["state"] for i in range(n)]))
            assert np.array_equal(win["action"], np.stack([ref[g + i]["action"] for i in range(n)]))
            assert np.array_equal(win["action"], np.stack([action_of(g + i) for i in range(n)]))
        g += n
    if kind == "images":  # PNG frames in the parquet: exactly the frames that were added
        win = ds.read_window(2, "cam", 0, LENGTHS[2], ["rgb"])
        assert np.array_equal(win["rgb"], np.stack(real_frames["cam"][12:21]))
    meta = json.loads(ds.episodes()[1]["meta"])
    assert meta["cameras"] == {"cam": "observation.images.cam", "wrist": "observation.images.wrist"}
    if kind != "images":
        assert meta["videos"]["cam"]["from_s"] == pytest.approx(0.7)  # v3.0 packs the episodes into one file


def test_camera_whose_videos_are_absent_is_left_out(lerobot_roots, tmp_path):
    root = tmp_path / "partial"
    shutil.copytree(lerobot_roots["av1"], root)
    shutil.rmtree(root / "videos" / "observation.images.wrist")
    res = d4d.ingest([str(root)], str(tmp_path / "ds"), progress=False)
    eps = d4d.open_dataset(str(tmp_path / "ds")).episodes()
    assert res.failures == [] and [e["cameras"] for e in eps] == [["cam"]] * 3
    assert json.loads(eps[0]["meta"])["absent_cameras"] == ["wrist"]


def test_reingest_is_noop(lerobot_roots, tmp_path):
    path = str(tmp_path / "ds")
    d4d.ingest([str(lerobot_roots["h264"])], path, progress=False)
    again = d4d.ingest([str(lerobot_roots["h264"])], path, progress=False)
    assert again.added == [] and again.skipped_duplicates == 3
    forced = d4d.ingest([str(lerobot_roots["h264"])], path, force=True, progress=False)
    assert len(forced.added) == 3


# ----- a v2.1 layout written here ----------------------------------------------------------


V21_FPS = 10


def v21_info() -> dict:
    """meta/info.json of the v2.1 layout: two video cameras, state, action and the index columns."""
    features = {
        f"observation.images.{c}": {
            "dtype": "video",
            "shape": [h, w, 3],
            "names": ["height", "width", "channels"],
            "info": {"video.codec": "h264", "video.fps": V21_FPS},
        }
        for c, (w, h) in SIZES.items()
    }
    features.update(
        {
            "observation.state": {"dtype": "float32", "shape": [3], "names": {"motors": ["a", "b", "c"]}},
            "action": {"dtype": "float32", "shape": [2], "names": ["x", "y"]},
            **{
                k: {"dtype": t, "shape": [1], "names": None}
                for k, t in (
                    ("timestamp", "float32"),
                    ("frame_index", "int64"),
                    ("episode_index", "int64"),
                    ("index", "int64"),
                    ("task_index", "int64"),
                )
            },
        }
    )
    return {
        "codebase_version": "v2.1",
        "robot_type": "toy_arm",
        "total_episodes": len(LENGTHS),
        "total_frames": sum(LENGTHS),
        "total_tasks": 2,
        "total_videos": 2 * len(LENGTHS),
        "total_chunks": 1,
        "chunks_size": 1000,
        "fps": V21_FPS,
        "splits": {"train": f"0:{len(LENGTHS)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": features,
    }


def write_v21_episode(root: Path, e: int, idx: list[int], frames: dict) -> None:
    """Episode e (global frames idx): its parquet rows and one H.264 mp4 per camera."""
    n = len(idx)
    table = pa.table(
        {
            "observation.state": pa.array([state_of(i).tolist() for i in idx], pa.list_(pa.float32(), 3)),
            "action": pa.array([action_of(i).tolist() for i in idx], pa.list_(pa.float32(), 2)),
            "timestamp": pa.array([i / V21_FPS for i in range(n)], pa.float32()),
            "frame_index": pa.array(range(n), pa.int64()),
            "episode_index": pa.array([e] * n, pa.int64()),
            "index": pa.array(idx, pa.int64()),
            "task_index": pa.array([e % 2] * n, pa.int64()),
        }
    )
    path = root / "data" / "chunk-000" / f"episode_{e:06d}.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)
    for cam in SIZES:
        vpath = root / "videos" / "chunk-000" / f"observation.images.{cam}" / f"episode_{e:06d}.mp4"
        vpath.parent.mkdir(parents=True, exist_ok=True)
        with av.open(str(vpath), "w") as c:
            s = c.add_stream("libx264", rate=V21_FPS, options={"g": "2", "crf": "18"})
            s.width, s.height, s.pix_fmt = SIZES[cam][0], SIZES[cam][1], "yuv420p"
            for i in idx:
                for p in s.encode(av.VideoFrame.from_ndarray(frames[cam][i], format="rgb24")):
                    c.mux(p)
            for p in s.encode():
                c.mux(p)


def write_v21(root: Path, frames: dict, absent_episode: int | None = None) -> None:
    """LeRobot v2.1 on disk: per-episode parquet and mp4 files, jsonl metadata (as lerobot 0.3 wrote it)."""
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(v21_info(), indent=2))
    (root / "meta" / "tasks.jsonl").write_text(
        "".join(json.dumps({"task_index": i, "task": f"task {i}"}) + "\n" for i in range(2))
    )
    (root / "meta" / "episodes.jsonl").write_text(
        "".join(
            json.dumps({"episode_index": e, "tasks": [f"task {e % 2}"], "length": n}) + "\n"
            for e, n in enumerate(LENGTHS)
        )
    )
    g = 0
    for e, n in enumerate(LENGTHS):
        if e != absent_episode:
            write_v21_episode(root, e, list(range(g, g + n)), frames)
        g += n


def test_v21_layout(real_frames, tmp_path, caplog):
    root = tmp_path / "v21"
    write_v21(root, real_frames, absent_episode=1)
    assert LeRobotSource.can_read(str(root))
    res = d4d.ingest([str(root)], str(tmp_path / "ds"), columns=LOSSLESS, progress=False)
    assert len(res.added) == 2 and len(res.failures) == 1
    assert "episode 1: file(s) absent: data/chunk-000/episode_000001.parquet" in res.failures[0]
    ds = d4d.open_dataset(str(tmp_path / "ds"))
    eps = ds.episodes()
    assert [json.loads(e["meta"])["lerobot"]["episode_index"] for e in eps] == [0, 2]
    for e, (index, first) in zip(eps, ((0, 0), (2, 12))):  # episode 2's frames start at global frame 12
        n = e["num_frames"]
        assert n == LENGTHS[index]
        for cam in SIZES:
            vpath = root / "videos" / "chunk-000" / f"observation.images.{cam}" / f"episode_{index:06d}.mp4"
            with av.open(str(vpath)) as c:
                ref = np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])
            win = ds.read_window(e["episode"], cam, 0, n, ["rgb", "state", "action", "timestamp"])
            assert np.array_equal(win["rgb"], ref)
            psnr = 10 * np.log10(
                255**2 / np.mean((win["rgb"] - np.stack(real_frames[cam][first : first + n]).astype(float)) ** 2)
            )
            assert psnr > 30
            assert np.array_equal(win["state"], np.stack([state_of(first + i) for i in range(n)]))
            assert np.array_equal(win["action"], np.stack([action_of(first + i) for i in range(n)]))
            np.testing.assert_allclose(win["timestamp"], np.arange(n) / 10, atol=1e-6)
        assert json.loads(e["meta"])["state_names"] == ["a", "b", "c"]
    assert eps[1]["task"] == "task 0"


def test_v21_reads_as_lerobot_reads_its_own_conversion(real_frames, tmp_path):
    """A v2.1 dataset, converted to v3.0 by the real lerobot converter: our v2.1 read equals LeRobot's own read."""
    from datasets4d.util.compat import import_lerobot_dataset

    LeRobotDataset = import_lerobot_dataset()
    from lerobot.datasets.v30.convert_dataset_v21_to_v30 import convert_dataset

    root = tmp_path / "local" / "v21"
    write_v21(root, real_frames)
    stats, g = [], 0
    for e, n in enumerate(LENGTHS):  # the converter aggregates per-episode stats (meta/episodes_stats.jsonl)
        vec = {
            k: np.stack([f(g + i) for i in range(n)])
            for k, f in (("observation.state", state_of), ("action", action_of))
        }
        stats.append(
            {
                "episode_index": e,
                "stats": {
                    k: {
                        "min": v.min(0).tolist(),
                        "max": v.max(0).tolist(),
                        "mean": v.mean(0).tolist(),
                        "std": v.std(0).tolist(),
                        "count": [n],
                    }
                    for k, v in vec.items()
                },
            }
        )
        g += n
    (root / "meta" / "episodes_stats.jsonl").write_text("".join(json.dumps(s) + "\n" for s in stats))
    convert_dataset("local/v21", root=tmp_path, push_to_hub=False)  # v3.0 in root, the v2.1 original in v21_old
    old = tmp_path / "local" / "v21_old"
    assert json.loads((old / "meta" / "info.json").read_text())["codebase_version"] == "v2.1"
    res = d4d.ingest([str(old), str(root)], str(tmp_path / "ds"), columns=LOSSLESS, progress=False)
    assert res.failures == [] and len(res.added) == 6
    ds = d4d.open_dataset(str(tmp_path / "ds"))
    theirs = LeRobotDataset("local/v21", root=root)
    g = 0
    for e, n in enumerate(LENGTHS):
        for cam in SIZES:
            ref = np.stack(
                [
                    (theirs[g + i][f"observation.images.{cam}"].numpy() * 255)
                    .round()
                    .astype(np.uint8)
                    .transpose(1, 2, 0)
                    for i in range(n)
                ]
            )
            for episode in (e, e + 3):  # read from the v2.1 layout, and from the converted v3.0 one
                win = ds.read_window(episode, cam, 0, n, ["rgb", "state"])
                assert np.array_equal(win["rgb"], ref), (episode, cam)
                assert np.array_equal(
                    win["state"], np.stack([theirs[g + i]["observation.state"].numpy() for i in range(n)])
                )
        g += n


def test_episodes_read_out_of_order_share_the_decoder(lerobot_roots):
    """Skipping an episode (already present) and reading the next ones: each still gets its own frames."""
    src = LeRobotSource(str(lerobot_roots["av1"]))
    ref = lerobot_reference(lerobot_roots["av1"])
    got = {}
    for i, ep in enumerate(src.episodes()):
        if i != 0:
            got[i] = [f.rgb["cam"] for f in ep.frames]
    assert np.array_equal(np.stack(got[1]), np.stack([r["cam"] for r in ref[7:12]]))
    assert np.array_equal(np.stack(got[2]), np.stack([r["cam"] for r in ref[12:21]]))
