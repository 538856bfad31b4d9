"""What a LeRobot dataset's metadata says: ``meta/info.json``, the task table and the episode index.

``meta/info.json`` names the features and the file layout; the episode index
(``meta/episodes.jsonl`` in v2.x, ``meta/episodes/*.parquet`` in v3.0) gives each episode's
rows, tasks and, in v3.0, the time span of its frames in a shared mp4 (several episodes per file).
"""

from __future__ import annotations

import json
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import pyarrow as pa
import pyarrow.parquet as pq

from datasets4d.errors import SourceError

SUPPORTED_VERSIONS = ("v2.0", "v2.1", "v3.0")
CAMERA_PREFIX = "observation.images."
STATE_KEY, ACTION_KEY = "observation.state", "action"


@dataclass
class EpisodeEntry:
    """One episode as the dataset's metadata lists it."""

    index: int
    length: int
    tasks: list[str]
    data_file: Path
    videos: dict[str, tuple[Path, float, float]] = field(default_factory=dict)  # key -> (file, from_s, to_s)


def camera_name(key: str) -> str:
    """Dataset camera name of a LeRobot feature key (observation.images.front -> front)."""
    return key[len(CAMERA_PREFIX) :] if key.startswith(CAMERA_PREFIX) else key


def _names(feature: dict) -> list[str] | None:
    names = feature.get("names")
    if isinstance(names, dict):  # older datasets: {"motors": [...]}
        names = [n for v in names.values() for n in (v if isinstance(v, list) else [v])]
    return [str(n) for n in names] if isinstance(names, list) else None


@contextmanager
def _metadata_errors(where: Path) -> Iterator[None]:
    """Turn a damaged metadata file (bad parquet, wrong JSON types) into one SourceError naming it."""
    try:
        yield
    except SourceError:
        raise
    except (OSError, pa.ArrowException, AttributeError, KeyError, TypeError, ValueError, IndexError) as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise SourceError(f"{where}: unreadable LeRobot metadata ({type(e).__name__}: {first})") from None


class LeRobotMeta:
    """The metadata of a dataset root: codebase version, fps, features, tasks and episodes."""

    def __init__(self, root: Path) -> None:
        self.root = root
        info_path = root / "meta" / "info.json"
        try:
            self.info = json.loads(info_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise SourceError(f"{info_path}: unreadable: {e}") from None
        self.version = str(self.info.get("codebase_version", "?"))
        if self.version not in SUPPORTED_VERSIONS:
            raise SourceError(
                f"{info_path}: codebase_version {self.version} not supported (reads {', '.join(SUPPORTED_VERSIONS)})"
            )
        self.fps = float(self.info.get("fps") or 0)
        if self.fps <= 0:
            raise SourceError(f"{info_path}: no fps")
        feats = self.info.get("features", {})
        self.video_keys = [k for k, f in feats.items() if f.get("dtype") == "video"]
        self.image_keys = [k for k, f in feats.items() if f.get("dtype") == "image"]
        self.state_names = _names(feats.get(STATE_KEY, {}))
        self.action_names = _names(feats.get(ACTION_KEY, {}))

    def tasks(self) -> dict[int, str]:
        """Task texts by task index (empty when the dataset has no task table)."""
        with _metadata_errors(self.root / "meta" / ("tasks.parquet" if self.version == "v3.0" else "tasks.jsonl")):
            return self._read_tasks()

    def _read_tasks(self) -> dict[int, str]:
        if self.version == "v3.0":
            path = self.root / "meta" / "tasks.parquet"
            if not path.is_file():
                return {}
            t = pq.read_table(path)
            text_col = (
                "task" if "task" in t.column_names else next((c for c in t.column_names if c != "task_index"), None)
            )
            if text_col is None:
                return {}
            return dict(zip(t["task_index"].to_pylist(), t[text_col].to_pylist()))
        path = self.root / "meta" / "tasks.jsonl"
        if not path.is_file():
            return {}
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        return {int(r["task_index"]): r["task"] for r in rows}

    def entries(self) -> list[EpisodeEntry]:
        """The episodes the metadata lists, with the files they live in."""
        with _metadata_errors(self.root / "meta"):
            return self._entries_v3() if self.version == "v3.0" else self._entries_v2()

    def _entries_v2(self) -> list[EpisodeEntry]:
        path = self.root / "meta" / "episodes.jsonl"
        if not path.is_file():
            raise SourceError(f"{self.root}: {self.version} dataset without meta/episodes.jsonl")
        chunk_size = int(self.info.get("chunks_size", 1000))
        out = []
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                r = json.loads(line)
                ep, length = int(r["episode_index"]), int(r["length"])
            except (json.JSONDecodeError, KeyError, ValueError) as e:
                raise SourceError(f"{path}: line {n}: {e}") from None
            chunk = ep // chunk_size
            data = self.root / self.info["data_path"].format(episode_chunk=chunk, episode_index=ep)
            videos = {}
            for key in self.video_keys:
                f = self.root / self.info["video_path"].format(episode_chunk=chunk, video_key=key, episode_index=ep)
                videos[key] = (f, 0.0, length / self.fps)
            tasks = r.get("tasks") or []
            out.append(EpisodeEntry(ep, length, [tasks] if isinstance(tasks, str) else list(tasks), data, videos))
        return out

    def _entries_v3(self) -> list[EpisodeEntry]:
        files = sorted((self.root / "meta" / "episodes").glob("*/*.parquet"))
        if not files:
            raise SourceError(f"{self.root}: v3.0 dataset without meta/episodes/*/*.parquet")
        want = ["episode_index", "length", "tasks", "data/chunk_index", "data/file_index"]
        for key in self.video_keys:
            want += [f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
        out = []
        for f in files:
            schema = pq.read_schema(f)
            t = pq.read_table(f, columns=[c for c in want if c in schema.names])
            out += [self._entry_v3(r) for r in t.to_pylist()]
        return sorted(out, key=lambda e: e.index)

    def _entry_v3(self, r: dict) -> EpisodeEntry:
        """One row of a v3.0 episode index: its data file and, per camera, the span of its shared video."""
        ep = int(r["episode_index"])
        data = self.root / self.info["data_path"].format(
            chunk_index=r["data/chunk_index"], file_index=r["data/file_index"]
        )
        videos = {}
        for key in self.video_keys:
            if r.get(f"videos/{key}/chunk_index") is None:
                continue
            vf = self.root / self.info["video_path"].format(
                video_key=key,
                chunk_index=r[f"videos/{key}/chunk_index"],
                file_index=r[f"videos/{key}/file_index"],
            )
            videos[key] = (vf, float(r[f"videos/{key}/from_timestamp"]), float(r[f"videos/{key}/to_timestamp"]))
        return EpisodeEntry(ep, int(r["length"]), list(r.get("tasks") or []), data, videos)
