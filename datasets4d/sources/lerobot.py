"""LeRobot datasets (codebase v2.0/v2.1 and v3.0) from a local root, read directly: parquet + PyAV.

The lerobot library is not needed: ``meta/info.json`` names the features and file
layout, the episode index (``meta/episodes.jsonl`` in v2.x, ``meta/episodes/*.parquet``
in v3.0) gives each episode's rows, tasks and, in v3.0, the time span of its frames in a
shared mp4 (several episodes per file). Every camera (``observation.images.*``, video in
any codec FFmpeg decodes, AV1 included, or PNG/JPEG bytes in the parquet for image
datasets) becomes a camera named after its key (``front`` for
``observation.images.front``); ``observation.state`` and ``action`` become state/action.
Each row's frame is the decoded frame nearest ``from_timestamp + timestamp`` (what LeRobot
itself returns), decoded with the same FFmpeg conversion, so pixels match exactly.

Absent files: an episode whose data file, or a video of a camera that other episodes have,
is absent is skipped with a warning. A camera with no video file at all (a dataset
downloaded without its videos) is left out; an episode left with no camera keeps its
tabular part (state, action, task) on a 1x1 black placeholder camera named ``none``
(the format needs an image per row; FORMAT.md reserves that name).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from contextlib import contextmanager
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from datasets4d.errors import SourceError
from datasets4d.format.records import EpisodeData, FrameData
from datasets4d.sources.base import Source
from datasets4d.sources.video.source import VideoReader, failed_episode, packet_digests

log = logging.getLogger("datasets4d.sources.lerobot")

READER_VERSION = "lerobot/1"
SUPPORTED_VERSIONS = ("v2.0", "v2.1", "v3.0")
CAMERA_PREFIX = "observation.images."
STATE_KEY, ACTION_KEY = "observation.state", "action"
#: Reserved camera name of tabular-only episodes (FORMAT.md, table `episodes`).
PLACEHOLDER_CAMERA = "none"
_PLACEHOLDER = np.zeros((1, 1, 3), np.uint8)
#: LeRobot's own default tolerance between a row's timestamp and its video frame.
DEFAULT_TOLERANCE_S = 1e-4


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


def _matrix(table: pa.Table, key: str) -> np.ndarray | None:
    """A vector feature as a float32 [rows, dim] array (fixed-size or variable lists)."""
    if key not in table.column_names:
        return None
    col = table[key].combine_chunks()
    if pa.types.is_fixed_size_list(col.type):
        return col.flatten().to_numpy(zero_copy_only=False).astype(np.float32).reshape(len(col), col.type.list_size)
    if pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
        return np.asarray(col.to_pylist(), np.float32).reshape(len(col), -1)
    return col.to_numpy(zero_copy_only=False).astype(np.float32).reshape(len(col), 1)


def _decode_image(value: Any, root: Path, where: str) -> np.ndarray:
    """An image cell of a LeRobot parquet ({bytes, path} struct) as uint8 RGB."""
    data = value.get("bytes") if isinstance(value, dict) else value
    if data is None and isinstance(value, dict) and value.get("path"):
        p = Path(value["path"])
        data = (p if p.is_absolute() else root / p).read_bytes()
    if data is None:
        raise SourceError(f"{where}: image cell holds neither bytes nor a path")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB)
    if img is None:
        raise SourceError(f"{where}: cannot decode the image bytes ({len(data)} bytes)")
    return img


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


class LeRobotSource(Source):
    """A LeRobot dataset root (v2.0, v2.1, v3.0): cameras, state, action, tasks, episodes, fps.

    Options: tolerance (seconds between a row's timestamp and its video frame; default
    max(1e-4, 1.5 time bases) as LeRobot checks), strict.
    """

    kind = "lerobot"
    description = "LeRobot v2.x/v3.0 dataset roots (parquet + mp4 of any codec, AV1 included), read directly"

    def __init__(self, uri: str, tolerance: float | None = None, **options: Any) -> None:
        super().__init__(uri, **options)
        self.root = Path(uri)
        info_path = self.root / "meta" / "info.json"
        if not info_path.is_file():
            raise SourceError(f"{uri}: not a LeRobot dataset (no meta/info.json)")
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
        self.tolerance = float(tolerance) if tolerance else None
        self.state_names = _names(feats.get(STATE_KEY, {}))
        self.action_names = _names(feats.get(ACTION_KEY, {}))
        self._table: tuple[Path, pa.Table] | None = None
        self._readers: dict[str, VideoReader] = {}

    @classmethod
    def can_read(cls, uri: str) -> bool:
        return "://" not in uri and os.path.isfile(os.path.join(uri, "meta", "info.json"))

    # ----- metadata ------------------------------------------------------------------------

    def _tasks_table(self) -> dict[int, str]:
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
            for r in t.to_pylist():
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
                out.append(EpisodeEntry(ep, int(r["length"]), list(r.get("tasks") or []), data, videos))
        return sorted(out, key=lambda e: e.index)

    def _rows(self, entry: EpisodeEntry) -> pa.Table:
        """The episode's rows of its data file, in frame order (the last file read stays cached)."""
        if self._table is None or self._table[0] != entry.data_file:
            self._table = (entry.data_file, pq.read_table(entry.data_file))
        t = self._table[1]
        if "episode_index" not in t.column_names:
            raise SourceError(f"{entry.data_file}: no episode_index column")
        rows = t.filter(pc.equal(t["episode_index"], entry.index))
        if "frame_index" in rows.column_names:
            rows = rows.sort_by("frame_index")
        return rows

    # ----- episodes ------------------------------------------------------------------------

    def episodes(self) -> Iterator[EpisodeData]:
        entries = self.entries()
        tasks_by_index = self._tasks_table()
        present = [k for k in self.video_keys if any(e.videos.get(k) and e.videos[k][0].is_file() for e in entries)]
        absent = [k for k in self.video_keys if k not in present]
        if absent:
            log.warning(
                "%s: no video file of camera(s) %s is present: ingesting without them", self.root, ", ".join(absent)
            )
        keys = present + self.image_keys
        digests = _VideoDigests(entries, present)
        try:
            for entry in entries:
                yield self._episode(entry, keys, absent, digests, tasks_by_index)
        finally:
            for r in self._readers.values():
                r.close()
            self._readers.clear()

    def _episode(
        self, entry: EpisodeEntry, keys: list[str], absent: list[str], digests: "_VideoDigests", tasks_by_index: dict
    ) -> EpisodeData:
        name = f"{self.root.name}/episode_{entry.index:06d}"
        uri = f"{self.root.resolve()}#episode={entry.index}"
        missing = [str(entry.data_file)] if not entry.data_file.is_file() else []
        for k in keys:
            if k in self.video_keys and (k not in entry.videos or not entry.videos[k][0].is_file()):
                missing.append(str(entry.videos[k][0]) if k in entry.videos else f"video of {k}")
        if missing:
            # "warn and skip": ingest reports the failed episode once and goes on with the others
            err = SourceError(
                f"{self.root}: episode {entry.index}: file(s) absent: {', '.join(os.path.relpath(m, self.root) for m in missing)}"
            )
            return failed_episode(name, uri, "", self.kind, err)
        try:
            rows = self._rows(entry)
        except (OSError, pa.ArrowException) as e:
            return failed_episode(
                name,
                uri,
                "",
                self.kind,
                SourceError(f"{entry.data_file}: unreadable parquet: {(str(e).strip().splitlines() or [''])[0]}"),
            )
        if rows.num_rows == 0:
            return failed_episode(
                name, uri, "", self.kind, SourceError(f"{entry.data_file}: no rows of episode {entry.index}")
            )
        tasks = entry.tasks
        if not tasks and "task_index" in rows.column_names:  # older metadata: tasks only per row
            tasks = sorted({tasks_by_index.get(i, "") for i in rows["task_index"].to_pylist()} - {""})
        cams = [camera_name(k) for k in keys] or [PLACEHOLDER_CAMERA]
        h = hashlib.sha256(f"lerobot episode {entry.index}\n".encode())
        h.update(_table_bytes(rows))
        for k in keys:
            if k in self.video_keys:  # image cameras are in the rows already
                h.update(f"{k}:{digests.get(k, entry)}\n".encode())
        meta: dict[str, Any] = {
            "reader": READER_VERSION,
            "lerobot": {
                "codebase_version": self.version,
                "episode_index": entry.index,
                "length": entry.length,
                "repo_id": self.info.get("repo_id"),
                "root": str(self.root.resolve()),
            },
            "cameras": {camera_name(k): k for k in keys} or {PLACEHOLDER_CAMERA: "placeholder: no camera data"},
            "tasks": tasks,
            "state_names": self.state_names,
            "action_names": self.action_names,
        }
        if entry.videos:
            meta["videos"] = {
                camera_name(k): {"file": os.path.relpath(f, self.root), "from_s": a, "to_s": b}
                for k, (f, a, b) in entry.videos.items()
                if k in keys
            }
        if absent:
            meta["absent_cameras"] = [camera_name(k) for k in absent]
        if not keys:
            meta["placeholder_camera"] = PLACEHOLDER_CAMERA
        if rows.num_rows != entry.length:
            log.warning(
                "%s: episode %d: metadata says %d frames, the data file holds %d",
                self.root,
                entry.index,
                entry.length,
                rows.num_rows,
            )
        return EpisodeData(
            name=name,
            cameras=cams,
            frames=self._frames(entry, rows, keys),
            fps=self.fps,
            source=self.kind,
            source_uri=uri,
            source_checksum=h.hexdigest(),
            embodiment="robot",
            robot_type=str(self.info.get("robot_type") or ""),
            task="; ".join(tasks),
            meta=meta,
        )

    def _reader(self, key: str, path: Path) -> VideoReader:
        """An open reader of `path` for camera `key`, kept across episodes that share the file."""
        r = self._readers.get(key)
        if r is not None and r.path != str(path):
            r.close()
            r = None
        if r is None:
            r = self._readers[key] = VideoReader(path)
        return r

    def _frames(self, entry: EpisodeEntry, rows: pa.Table, keys: list[str]) -> Iterator[FrameData]:
        ts = (
            rows["timestamp"].to_numpy().astype(np.float64)
            if "timestamp" in rows.column_names
            else np.arange(rows.num_rows) / self.fps
        )
        state, action = _matrix(rows, STATE_KEY), _matrix(rows, ACTION_KEY)
        streams: dict[str, Iterator] = {}
        for k in (k for k in keys if k in self.video_keys):
            path, start, _ = entry.videos[k]
            reader = self._reader(k, path)
            tol = self.tolerance or max(DEFAULT_TOLERANCE_S, 1.5 * float(Fraction(reader.info.time_base)))
            streams[camera_name(k)] = reader.read_nearest((start + ts).tolist(), tol)
        images = {camera_name(k): rows[k].to_pylist() for k in self.image_keys if k in keys}
        for i in range(rows.num_rows):
            rgb = {cam: next(it).rgb for cam, it in streams.items()}
            for cam, cells in images.items():
                rgb[cam] = _decode_image(
                    cells[i], self.root, f"{entry.data_file}: episode {entry.index} frame {i} camera {cam}"
                )
            if not keys:
                rgb[PLACEHOLDER_CAMERA] = _PLACEHOLDER
            yield FrameData(
                timestamp=float(ts[i] - ts[0]),
                rgb=rgb,
                state=None if state is None else state[i],
                action=None if action is None else action[i],
            )


class _VideoDigests:
    """Packet checksums of every (camera, episode), one demux pass per video file, made when first asked."""

    def __init__(self, entries: list[EpisodeEntry], keys: list[str]) -> None:
        self._users: dict[Path, list[tuple[str, EpisodeEntry]]] = {}
        for e in entries:
            for k in keys:
                if k in e.videos:
                    self._users.setdefault(e.videos[k][0], []).append((k, e))
        self._done: dict[tuple[str, int], str] = {}

    def get(self, key: str, entry: EpisodeEntry) -> str:
        if (key, entry.index) not in self._done:
            path = entry.videos[key][0]
            users = self._users.get(path, [(key, entry)])
            try:
                digests = packet_digests(str(path), [(e.videos[k][1], e.videos[k][2]) for k, e in users])
            except SourceError as err:
                log.warning("%s", err)  # the episodes of this file then fail when their frames are read
                digests = ["unreadable"] * len(users)
            self._done.update({(k, e.index): d for (k, e), d in zip(users, digests)})
        return self._done[(key, entry.index)]


def _table_bytes(t: pa.Table) -> bytes:
    """A canonical byte form of a table's content (Arrow IPC, no schema metadata), for checksums."""
    t = t.replace_schema_metadata(None).combine_chunks()
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, t.schema) as w:
        w.write_table(t)
    return sink.getvalue().to_pybytes()
