"""LeRobot v3.0 export: the layout `lerobot.datasets.LeRobotDataset(repo_id, root=OUT)` loads.

```
OUT/meta/info.json                                   codebase_version v3.0, fps, features, paths
OUT/meta/stats.json                                  from the summaries (datasets4d.analysis.lerobot_stats)
OUT/meta/tasks.parquet                               task text (index) -> task_index
OUT/meta/episodes/chunk-000/file-000.parquet         per episode: length, index range, file indices, timestamps, stats
OUT/data/chunk-CCC/file-FFF.parquet                  one file per episode: state, action, timestamp, indices
OUT/videos/observation.images.CAM/chunk-CCC/file-FFF.mp4   one H.264 video per episode and camera
```

Episodes are renumbered 0..N-1 in episode order (the datasets4d id is kept in
``meta/info.json["datasets4d"]``); timestamps are frame_index / fps, which is what
LeRobot requires of its video frames. Every exported episode must share fps, cameras,
image sizes and state/action lengths, as a LeRobot dataset has one feature set.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from datasets4d.analysis.lerobot_stats import lerobot_stats
from datasets4d.analysis.stats import load_episodes
from datasets4d.core.dataset import Dataset
from datasets4d.export.base import Exporter, ExportError, progress_bar
from datasets4d.export.video import Mp4Writer

CHUNK_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
READ = 64  # frames decoded per window


def camera_key(cam: str) -> str:
    """The LeRobot feature name of a camera's video."""
    return f"observation.images.{cam}"


def _check_uniform(rows: list[dict]) -> dict[str, Any]:
    """The one feature set all episodes share, or an ExportError naming the first difference."""
    first = rows[0]
    for r in rows[1:]:
        for key in ("fps", "cameras", "widths", "heights", "state_dim", "action_dim"):
            if r[key] != first[key]:
                raise ExportError(
                    f"LeRobot needs one {key} for all episodes: episode {first['episode']} has {first[key]}, "
                    f"episode {r['episode']} has {r[key]}; export them separately with --episodes"
                )
    if abs(first["fps"] - round(first["fps"])) > 1e-6:
        raise ExportError(f"LeRobot stores an integer fps; episode {first['episode']} has {first['fps']}")
    return first


def _features(first: dict, meta: dict) -> dict[str, dict]:
    feats: dict[str, dict] = {}
    for key, dim, names_key in (
        ("observation.state", first["state_dim"], "state_names"),
        ("action", first["action_dim"], "action_names"),
    ):
        if dim:
            names = meta.get(names_key)
            feats[key] = {
                "dtype": "float32",
                "shape": [dim],
                "names": list(names)
                if names and len(names) == dim
                else [f"{key.split('.')[-1]}_{i}" for i in range(dim)],
            }
    fps = int(round(first["fps"]))
    for cam, w, h in zip(first["cameras"], first["widths"], first["heights"]):
        w2, h2 = w + w % 2, h + h % 2
        feats[camera_key(cam)] = {
            "dtype": "video",
            "shape": [h2, w2, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": h2,
                "video.width": w2,
                "video.codec": "h264",
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": 3,
                "has_audio": False,
            },
        }
    feats["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
    for k in ("frame_index", "episode_index", "index", "task_index"):
        feats[k] = {"dtype": "int64", "shape": [1], "names": None}
    return feats


@dataclass
class _Run:
    """What every episode of one export shares."""

    ds: Dataset
    out: Path
    features: dict[str, dict]
    fps: int
    crf: int
    tasks: dict[str, int]
    bar: Any


class LeRobotExporter(Exporter):
    """LeRobot v3.0: one parquet file and one H.264 video per camera for each episode, plus meta/."""

    name = "lerobot"
    description = "LeRobot v3.0 (parquet + H.264 videos + meta), loadable by lerobot.datasets.LeRobotDataset"

    def export(
        self, ds: Dataset, out: Path, episodes: list[dict], crf: int = 18, progress: bool = True, **_: Any
    ) -> dict:
        """Write the episodes (renumbered 0..N-1) and meta/; returns frame and task counts and the features."""
        first = _check_uniform(episodes)
        wanted = {r["episode"] for r in episodes}
        rows = [r for r in load_episodes(ds) if r["episode"] in wanted]
        tasks = {t: i for i, t in enumerate(dict.fromkeys(r["task"] or "" for r in rows))}
        run = _Run(ds, out, _features(first, rows[0]["meta"]), int(round(first["fps"])), crf, tasks, None)
        run.bar = progress_bar(progress, rows, "lerobot")
        ep_records = []
        index = 0
        for new_id, r in enumerate(rows):
            ep_records.append(self._write_episode(run, r, new_id, index))
            index += r["num_frames"]
        if run.bar is not None:
            run.bar.close()
        self._write_meta(run, first, rows, ep_records, index)
        return {"frames": index, "tasks": len(tasks), "features": list(run.features)}

    def _write_episode(self, run: _Run, r: dict, new_id: int, index: int) -> dict[str, Any]:
        """Write an episode's data file and videos; returns its row of meta/episodes."""
        import pyarrow.parquet as pq

        chunk, file = divmod(new_id, CHUNK_SIZE)
        n = r["num_frames"]
        table = self._episode_table(run.ds, r, new_id, index, run.tasks[r["task"] or ""], run.features, run.fps)
        path = run.out / DATA_PATH.format(chunk_index=chunk, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        rec: dict[str, Any] = {
            "episode_index": new_id,
            "tasks": [r["task"] or ""],
            "length": n,
            "data/chunk_index": chunk,
            "data/file_index": file,
            "dataset_from_index": index,
            "dataset_to_index": index + n,
        }
        for cam in r["cameras"]:
            key = camera_key(cam)
            vpath = run.out / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)
            vpath.parent.mkdir(parents=True, exist_ok=True)
            self._write_video(run.ds, r, cam, vpath, run.fps, run.crf, run.bar)
            rec.update(
                {
                    f"videos/{key}/chunk_index": chunk,
                    f"videos/{key}/file_index": file,
                    f"videos/{key}/from_timestamp": 0.0,
                    f"videos/{key}/to_timestamp": n / run.fps,
                }
            )
        for feat, st in _episode_stats(run.ds, r, new_id, index).items():
            for stat, value in st.items():
                rec[f"stats/{feat}/{stat}"] = value
        rec["meta/episodes/chunk_index"], rec["meta/episodes/file_index"] = 0, 0
        return rec

    def _write_meta(self, run: _Run, first: dict, rows: list[dict], ep_records: list[dict], frames: int) -> None:
        """meta/episodes, meta/tasks.parquet, meta/stats.json and meta/info.json."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        out = run.out
        path = out / "meta/episodes/chunk-000/file-000.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(ep_records), path)
        self._write_tasks(out, run.tasks)
        stats = lerobot_stats(run.ds, rows, camera_keys={c: camera_key(c) for c in first["cameras"]})
        (out / "meta/stats.json").write_text(json.dumps(stats, indent=1))
        info = {
            "codebase_version": "v3.0",
            "robot_type": first["robot_type"] or None,
            "total_episodes": len(rows),
            "total_frames": frames,
            "total_tasks": len(run.tasks),
            "chunks_size": CHUNK_SIZE,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 500,
            "fps": run.fps,
            "splits": {"train": f"0:{len(rows)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH,
            "features": run.features,
            "datasets4d": {"dataset": run.ds.uri, "commit": run.ds.version, "episodes": [r["episode"] for r in rows]},
        }
        (out / "meta/info.json").write_text(json.dumps(info, indent=4))

    def _episode_table(self, ds: Dataset, r: dict, new_id: int, index: int, task_index: int, features: dict, fps: int):
        import pyarrow as pa

        n = r["num_frames"]
        cols: dict[str, Any] = {}
        cam = r["cameras"][0]
        for key, col in (("observation.state", "state"), ("action", "action")):
            if key in features:
                v = ds.read_window(r["episode"], cam, 0, n, [col])[col].astype(np.float32)
                cols[key] = pa.FixedSizeListArray.from_arrays(pa.array(v.ravel(), pa.float32()), v.shape[1])
        frame_index = np.arange(n, dtype=np.int64)
        cols["timestamp"] = pa.array((frame_index / fps).astype(np.float32))
        cols["frame_index"] = pa.array(frame_index)
        cols["episode_index"] = pa.array(np.full(n, new_id, np.int64))
        cols["index"] = pa.array(frame_index + index)
        cols["task_index"] = pa.array(np.full(n, task_index, np.int64))
        return pa.table(cols)

    def _write_video(self, ds: Dataset, r: dict, cam: str, path: Path, fps: int, crf: int, bar) -> None:
        i = r["cameras"].index(cam)
        with Mp4Writer(str(path), r["widths"][i], r["heights"][i], fps, crf=crf) as w:
            for start in range(0, r["num_frames"], READ):
                length = min(READ, r["num_frames"] - start)
                for img in ds.read_window(r["episode"], cam, start, length, ["rgb"])["rgb"]:
                    w.add(img)
                if bar is not None:
                    bar.update(length)

    def _write_tasks(self, out: Path, tasks: dict[str, int]) -> None:
        try:
            import pandas as pd
        except ImportError:
            raise ExportError(
                "the LeRobot export needs pandas (LeRobot reads meta/tasks.parquet with a pandas index)"
            ) from None
        df = pd.DataFrame({"task_index": list(tasks.values())}, index=list(tasks.keys()))
        df.to_parquet(out / "meta/tasks.parquet")


def _episode_stats(ds: Dataset, r: dict, new_id: int, index: int) -> dict[str, dict[str, list]]:
    """The episode's statistics in LeRobot's layout, its index features renumbered as exported."""
    st = lerobot_stats(ds, [r], camera_keys={c: camera_key(c) for c in r["cameras"]})
    st["episode_index"] = {k: ([float(new_id)] if k != "count" else v) for k, v in st["episode_index"].items()}
    st["index"] = {k: ([x + index for x in v] if k not in ("count", "std") else v) for k, v in st["index"].items()}
    return st
