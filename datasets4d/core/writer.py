"""Writing: batched episode writer with bounded memory, and the one atomic commit every write ends in.

Rows are encoded as they arrive and written to uncommitted Lance fragments once the
buffer passes `flush_bytes`; nothing is visible until :func:`commit_tables` appends the
fragments to each table and replaces the card. A fragment never mixes a finished
episode with an unfinished one, so an episode that fails half-way is dropped whole.
"""

from __future__ import annotations

import json
import os
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import ExitStack
from typing import Any, Callable

import lance
import numpy as np
import pyarrow as pa
from lance.fragment import write_fragments

from datasets4d.codecs import from_spec
from datasets4d.codecs.base import CodecError
from datasets4d.core.dataset import Dataset, annotation_table_schema, code_version, now_iso
from datasets4d.errors import D4DError, SchemaMismatch, SourceError
from datasets4d.format import storage
from datasets4d.format.records import EpisodeData, FrameData
from datasets4d.format.schema import CARD_NAME, EMBODIMENTS, EPISODES_SCHEMA, FRAMES_SCHEMA, SUMMARIES_TABLE
from datasets4d.summaries.summary import EpisodeSummary

HISTORY_KEEP = 200
#: Threads encoding still-image frames (JPEG/PNG RGB, depth) beside the thread reading the source;
#: the codecs release the GIL, so encoding overlaps decoding. D4D_ENCODE_THREADS overrides (1 = inline).
ENCODE_THREADS = int(os.environ.get("D4D_ENCODE_THREADS") or min(4, os.cpu_count() or 1))

_pools: dict[tuple[int, int], ThreadPoolExecutor] = {}


def encode_pool(threads: int) -> ThreadPoolExecutor | None:
    """This process's pool of `threads` frame-encoding threads (made again after a fork); None: encode inline."""
    if threads <= 1:
        return None
    key = (os.getpid(), threads)
    if key not in _pools:
        _pools[key] = ThreadPoolExecutor(threads, thread_name_prefix="d4d-encode")
    return _pools[key]


def _encode(fn: Callable[[np.ndarray], Any], arr: np.ndarray, where: str) -> Any:
    """fn(arr): a frame codec's bytes or a video encoder's packets; an array the codec refuses names its frame."""
    try:
        return fn(arr)
    except CodecError as e:
        raise SourceError(f"{where}: {e}") from None


def _resolved(value: Any) -> Any:
    return value.result() if isinstance(value, Future) else value


class TableBuffer:
    """Rows bound for one table, split into finished episodes and the episode in progress."""

    def __init__(self, uri: str, schema: pa.Schema) -> None:
        self.uri = uri
        self.schema = schema
        self.done: list[dict] = []
        self.current: list[dict] = []
        self.fragments: list = []  # uncommitted fragments of finished episodes, in row order
        self.current_fragments: list = []
        self.nbytes = 0

    def add(self, row: dict, nbytes: int) -> None:
        """Buffer one row of the episode in progress."""
        self.current.append(row)
        self.nbytes += nbytes

    def end_episode(self) -> None:
        """The episode in progress is complete: its rows and fragments join the finished ones."""
        if self.current_fragments:
            self.flush()  # rows buffered before must precede this episode's fragments
            self.fragments += self.current_fragments
            self.current_fragments = []
        else:
            self.done += self.current
            self.current = []

    def abort_episode(self) -> None:
        """Drop every row and fragment of the episode in progress (their files stay unreferenced)."""
        self.current = []
        self.current_fragments = []

    def flush(self) -> None:
        """Write buffered rows to fragments: finished rows and in-progress rows kept apart."""
        self.fragments += self._write(self.done)
        self.done = []
        self.current_fragments += self._write(self.current)
        self.current = []
        self.nbytes = 0

    def take(self) -> list:
        """All fragments of finished episodes (flushing what is still buffered)."""
        self.fragments += self._write(self.done)
        self.done = []
        frags, self.fragments = self.fragments, []
        return frags

    def _write(self, rows: list[dict]) -> list:
        if not rows:
            return []
        table = pa.Table.from_pylist(rows, schema=self.schema)
        return write_fragments(table, self.uri, schema=self.schema, storage_options=storage.storage_options())


def commit_tables(
    uri: str,
    appends: dict[str, tuple[pa.Schema, list]],
    update_card: Callable[[dict, dict[str, int]], None],
    op: str,
    detail: dict | None = None,
) -> dict:
    """Append fragments to tables and replace the card: the single commit of a write.

    Holds the short commit lock. Table versions newer than the card's pins (left by a
    writer that died before its card replace) are rolled back first. Returns the new card.
    """
    with storage.lock(uri, "commit", op, wait_s=120.0):
        card = json.loads(storage.read_text(storage.join(uri, CARD_NAME)))
        versions: dict[str, int] = {}
        opts = storage.storage_options()
        for name, (schema, fragments) in appends.items():
            table_uri = Dataset(uri, card).table_uri(name)
            in_tables = name in (
                "frames",
                "episodes",
                SUMMARIES_TABLE,
            )  # pinned in card["tables"], not as an annotation
            pinned = card["tables"].get(name) if in_tables else card["annotations"].get(name, {}).get("version")
            if pinned is None:
                latest = _latest_version(table_uri)
                operation = lance.LanceOperation.Overwrite(schema, fragments)
                ds = lance.LanceDataset.commit(table_uri, operation, read_version=latest, storage_options=opts)
            else:
                current = lance.dataset(table_uri, storage_options=opts)
                if current.version != pinned:
                    current.checkout_version(pinned).restore()
                    current = lance.dataset(table_uri, storage_options=opts)
                if not fragments:
                    versions[name] = current.version
                    continue
                operation = lance.LanceOperation.Append(fragments)
                ds = lance.LanceDataset.commit(table_uri, operation, read_version=current.version, storage_options=opts)
            versions[name] = ds.version
        update_card(card, versions)
        card["commit"] = int(card["commit"]) + 1
        card["updated_at"] = now_iso()
        card["code_version"] = code_version()
        card.setdefault("history", []).append({"commit": card["commit"], "time": now_iso(), "op": op, **(detail or {})})
        card["history"] = card["history"][-HISTORY_KEEP:]
        storage.write_text_atomic(storage.join(uri, CARD_NAME), json.dumps(card, indent=1))
        return card


def _latest_version(table_uri: str) -> int | None:
    try:
        return lance.dataset(table_uri, storage_options=storage.storage_options()).version
    except (OSError, ValueError):
        return None


class EpisodeWriter:
    """Appends episodes to a dataset; use as a context manager, which commits on a clean exit.

    Holds the dataset's writer lock while open. `commit()` may also be called in between
    (e.g. once per source file): each call is one atomic commit.
    """

    def __init__(
        self,
        ds: Dataset,
        purpose: str = "write",
        wait_s: float = 0.0,
        flush_bytes: int = 64 << 20,
        encode_threads: int | None = None,
    ) -> None:
        self.ds = ds
        self.encode_threads = ENCODE_THREADS if encode_threads is None else encode_threads
        self.purpose = purpose
        self.wait_s = wait_s
        self.flush_bytes = flush_bytes
        self._stack = ExitStack()
        self.committed_episodes: list[int] = []
        self._episode_rows: list[dict] = []

    # ----- lifecycle -----------------------------------------------------------------------

    def __enter__(self) -> "EpisodeWriter":
        self._stack.enter_context(storage.lock(self.ds.uri, "writer", self.purpose, wait_s=self.wait_s))
        try:
            self.ds = self.ds.reopen()
            self._next_episode = max(self.ds.episode_ids(), default=-1) + 1
            self._next_row = self.ds.num_rows
            self._frames = TableBuffer(self.ds.table_uri("frames"), FRAMES_SCHEMA)
            self._ann: dict[str, TableBuffer] = {}
            self._ann_entries: dict[str, dict] = {}
        except BaseException:
            self._stack.close()
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                self.commit()
        finally:
            self._stack.close()

    # ----- episodes ------------------------------------------------------------------------

    def add(self, episode: EpisodeData) -> int:
        """Encode and buffer one whole episode; returns its id. On error nothing of it is kept."""
        if episode.embodiment not in EMBODIMENTS:
            raise SourceError(f"{episode.source_uri}: embodiment {episode.embodiment!r} not one of {EMBODIMENTS}")
        if not episode.cameras:
            raise SourceError(f"{episode.source_uri}: episode {episode.name!r} has no camera")
        eid = self._next_episode
        try:
            row = self._write_frames(eid, episode)
        except BaseException:
            self._frames.abort_episode()
            for buf in self._ann.values():
                buf.abort_episode()
            raise
        self._frames.end_episode()
        for buf in self._ann.values():
            buf.end_episode()
        self._episode_rows.append(row)
        self._next_episode += 1
        self._next_row += row["num_frames"] * len(episode.cameras)
        return eid

    def _write_frames(self, eid: int, ep: EpisodeData) -> dict:
        cams = list(ep.cameras)
        rgb_codec = from_spec(self.ds.card["columns"]["rgb"])
        depth_codec = from_spec(self.ds.card["columns"]["depth"])
        video = rgb_codec.kind == "video"
        encoders: dict[str, Any] = {}
        pending: deque[list[dict]] = deque()  # frame-major rows waiting for their video packets
        waiting: dict[str, deque[dict]] = {c: deque() for c in cams}
        sizes: dict[str, tuple[int, int]] = {}
        summary = EpisodeSummary()
        ann_codecs = {n: {c: from_spec(s) for c, s in spec.columns.items()} for n, spec in ep.annotations.items()}
        for name, spec in ep.annotations.items():
            self._annotation_buffer(name, spec)
        n = 0
        last_t = -np.inf
        has_depth = has_pose = False
        state_dim = action_dim = 0

        pool = encode_pool(self.encode_threads)
        window = 4 * self.encode_threads  # frames being encoded at most: bounds memory, keeps every thread busy

        def where(cam: str) -> str:
            return f"{ep.source_uri}: episode {ep.name!r} frame {n} camera {cam!r}"

        def encode(codec: Any, arr: np.ndarray, cam: str) -> bytes | Future:
            return (
                pool.submit(_encode, codec.encode, arr, where(cam)) if pool else _encode(codec.encode, arr, where(cam))
            )

        def emit_ready(ahead: int) -> None:
            """Buffer the leading frames whose bytes are all there, waiting for encodes only beyond `ahead` frames."""
            while pending and all(r["rgb"] is not None for r in pending[0]):
                if len(pending) <= ahead and not all(
                    f.done() for r in pending[0] for f in (r["rgb"], r["depth"]) if isinstance(f, Future)
                ):
                    break
                for r in pending.popleft():
                    r["rgb"], r["depth"] = _resolved(r["rgb"]), _resolved(r["depth"])
                    self._frames.add(r, len(r["rgb"]) + len(r["depth"] or b""))

        for frame in ep.frames:
            if frame.timestamp < last_t:
                raise SourceError(
                    f"{ep.source_uri}: episode {ep.name!r} frame {n}: timestamp {frame.timestamp} goes backwards"
                )
            last_t = frame.timestamp
            rows = []
            for cam in cams:
                img = frame.rgb.get(cam) if frame.rgb else None
                if img is None:
                    raise SourceError(f"{ep.source_uri}: episode {ep.name!r} frame {n}: no image from camera {cam!r}")
                h, w = img.shape[:2]
                if sizes.setdefault(cam, (w, h)) != (w, h):
                    raise SourceError(
                        f"{ep.source_uri}: camera {cam!r} changes size at frame {n} ({sizes[cam]} -> {(w, h)})"
                    )
                depth = frame.depth.get(cam) if frame.depth else None
                pose = frame.pose.get(cam) if frame.pose else None
                k = frame.intrinsics.get(cam) if frame.intrinsics else None
                row = {
                    "episode": eid,
                    "camera": cam,
                    "frame": n,
                    "timestamp": float(frame.timestamp),
                    "width": w,
                    "height": h,
                    "rgb": None,
                    "depth": encode(depth_codec, depth, cam) if depth is not None else None,
                    "intrinsics": None if k is None else np.asarray(k, np.float32).reshape(9).tolist(),
                    "pose": None if pose is None else np.asarray(pose, np.float64).reshape(16).tolist(),
                    "state": None if frame.state is None else np.asarray(frame.state, np.float32).ravel().tolist(),
                    "action": None if frame.action is None else np.asarray(frame.action, np.float32).ravel().tolist(),
                }
                has_depth |= depth is not None
                has_pose |= pose is not None
                if video:
                    if cam not in encoders:
                        encoders[cam] = rgb_codec.encoder(w, h)
                    waiting[cam].append(row)
                    for pkt in _encode(encoders[cam].add, img, where(cam)):
                        waiting[cam].popleft()["rgb"] = pkt
                else:
                    row["rgb"] = encode(rgb_codec, img, cam)
                rows.append(row)
                if cam == cams[0]:
                    summary.add(frame, depth)
                self._write_frame_annotations(eid, n, cam, frame, ann_codecs)
            if frame.state is not None:
                state_dim = len(rows[0]["state"])
            if frame.action is not None:
                action_dim = len(rows[0]["action"])
            pending.append(rows)
            emit_ready(window)
            n += 1
            if self._buffered_bytes() > self.flush_bytes:
                self._flush()
        for cam, enc in encoders.items():
            for pkt in enc.flush():
                waiting[cam].popleft()["rgb"] = pkt
        emit_ready(0)  # the end: wait for every encode
        if n == 0:
            raise SourceError(f"{ep.source_uri}: episode {ep.name!r} has no frames")
        if pending:
            raise D4DError(
                f"{ep.source_uri}: video encoder returned too few packets for camera(s) of episode {ep.name!r}"
            )
        return {
            "episode": eid,
            "name": ep.name,
            "source": ep.source,
            "source_uri": ep.source_uri,
            "source_checksum": ep.source_checksum,
            "embodiment": ep.embodiment,
            "robot_type": ep.robot_type,
            "cameras": cams,
            "widths": [sizes[c][0] for c in cams],
            "heights": [sizes[c][1] for c in cams],
            "fps": float(ep.fps),
            "num_frames": n,
            "row_offset": self._next_row,
            "duration_s": n / ep.fps if ep.fps else float(last_t),
            "has_depth": has_depth,
            "has_pose": has_pose,
            "state_dim": state_dim,
            "action_dim": action_dim,
            "task": ep.task,
            "meta": json.dumps({"converter": code_version(), **ep.meta}),
            "summary": json.dumps(summary.to_dict()),
            "ingested_at": now_iso(),
        }

    def _annotation_buffer(self, name: str, spec) -> TableBuffer:
        existing = self.ds.annotations().get(name)
        if existing and existing["columns"] != spec.columns:
            raise SchemaMismatch(
                f"{self.ds.uri}: annotation {name!r} exists with columns {existing['columns']}, source gives {spec.columns}"
            )
        if name not in self._ann:
            entry = {
                "kind": spec.kind,
                "columns": spec.columns,
                "scope": "frame",
                "provenance": {"time": now_iso(), **spec.provenance},
            }
            self._ann_entries[name] = entry
            self._ann[name] = TableBuffer(self.ds.table_uri(name), annotation_table_schema(entry))
        return self._ann[name]

    def _write_frame_annotations(self, eid: int, n: int, cam: str, frame: FrameData, codecs: dict) -> None:
        for name, cols in codecs.items():
            values = (frame.annotations or {}).get(name, {}).get(cam)
            if values is None:
                raise SourceError(f"episode {eid} frame {n}: annotation {name!r} missing for camera {cam!r}")
            row = {"episode": eid, "camera": cam, "frame": n}
            for col, codec in cols.items():
                row[col] = codec.encode(values[col])
            self._ann[name].add(row, sum(len(row[c]) for c in cols))

    def _buffered_bytes(self) -> int:
        return self._frames.nbytes + sum(b.nbytes for b in self._ann.values())

    def _flush(self) -> None:
        self._frames.flush()
        for b in self._ann.values():
            b.flush()

    # ----- commit --------------------------------------------------------------------------

    def commit(self) -> int:
        """Make every episode added so far visible, in one atomic commit; returns the commit number."""
        if not self._episode_rows:
            return self.ds.version
        rows, self._episode_rows = self._episode_rows, []
        appends = {
            "frames": (FRAMES_SCHEMA, self._frames.take()),
            "episodes": (EPISODES_SCHEMA, self._episode_fragments(rows)),
        }
        for name, buf in self._ann.items():
            appends[name] = (buf.schema, buf.take())
        entries = dict(self._ann_entries)

        def update(card: dict, versions: dict[str, int]) -> None:
            card["tables"]["frames"] = versions["frames"]
            card["tables"]["episodes"] = versions["episodes"]
            for name, entry in entries.items():
                merged = {**entry, **{k: v for k, v in card["annotations"].get(name, {}).items() if k == "provenance"}}
                merged["version"] = versions[name]
                card["annotations"][name] = merged

        card = commit_tables(self.ds.uri, appends, update, self.purpose, {"episodes": [r["episode"] for r in rows]})
        self.committed_episodes += [r["episode"] for r in rows]
        self.ds = Dataset(self.ds.uri, card)
        return card["commit"]

    def _episode_fragments(self, rows: list[dict]) -> list:
        table = pa.Table.from_pylist(rows, schema=EPISODES_SCHEMA)
        return write_fragments(
            table, self.ds.table_uri("episodes"), schema=EPISODES_SCHEMA, storage_options=storage.storage_options()
        )
