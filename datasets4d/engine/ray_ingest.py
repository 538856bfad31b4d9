"""Ingest on Ray: sources are read and encoded by workers in parallel; the driver assigns ids and commits.

Episode ids are written into every `frames` row, so they must be known before a worker
encodes anything. The design (the simplest correct one we found):

1. **probe** (parallel, no frame decoding beyond each episode's first frame): a task per
   input lists its episodes (name, source checksum, whether the first frame reads).
2. **reserve** (driver, input order): duplicates (by checksum) are skipped, episodes whose
   first frame fails are recorded as failures, and every other episode gets the next id,
   exactly as the local engine would number them.
3. **encode** (parallel): a task per chunk of an input's episodes writes their frames
   (and source-given annotations) with the reserved ids as uncommitted Lance fragments,
   through the same :class:`~datasets4d.writer.EpisodeWriter` code as a local ingest.
4. **commit** (driver): results are committed in id order, a ready prefix at a time; the
   driver sets each episode's ``row_offset`` (the rows before it) and replaces the card once
   per commit via :func:`~datasets4d.writer.commit_tables`.

The driver holds the dataset's writer lock for the whole run, like a local ingest. An
episode that fails *after* its first frame (e.g. a truncated file) leaves its reserved id
unused: ids stay unique and increasing in commit order, with a gap where the local
engine would have reused the id. A killed driver leaves the last commit intact and a
re-run skips every committed episode by its checksum.
"""

from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass, field
from typing import Any, Iterable

import pyarrow as pa
from lance.fragment import write_fragments

from datasets4d.core.dataset import Dataset, annotation_table_schema
from datasets4d.core.writer import EpisodeWriter, TableBuffer, commit_tables
from datasets4d.engine.ingest import IngestResult
from datasets4d.engine.ray_annotate import (
    DEFAULT_MAX_RETRIES,
    bounded_map,
    cluster,
    cluster_resources,
    ray_error_message,
    task_memory_peak,
    task_memory_start,
)
from datasets4d.errors import D4DError, DatasetNotFound
from datasets4d.format import storage
from datasets4d.format.schema import EPISODES_SCHEMA, FRAMES_SCHEMA
from datasets4d.sources.base import resolve_source

log = logging.getLogger("datasets4d.engine.ray_ingest")

FLUSH_BYTES = 32 << 20  # per worker: rows buffered before they go to a fragment


# ----- probe ---------------------------------------------------------------------------------------------


@dataclass
class ProbedEpisode:
    """One episode of an input as listed by the probe."""

    name: str
    checksum: str
    error: str = ""  # its first frame failed: the local engine would record this and give it no id


@dataclass
class Probe:
    """What an input holds: its episodes in source order, and an error that ended the listing."""

    uri: str
    episodes: list[ProbedEpisode] = field(default_factory=list)
    error: str = ""


def probe_input_task(uri: str, kind: str, strict: bool, options: dict) -> Probe:
    """Ray task: list an input's episodes without encoding them (each one's first frame is read)."""
    probe = Probe(uri)
    try:
        src = resolve_source(uri, kind, strict=strict, **options)
        for ep in src.episodes():
            item = ProbedEpisode(ep.name, ep.source_checksum)
            frames = iter(ep.frames)
            try:
                next(frames, None)
            except D4DError as e:
                item.error = str(e)
            finally:
                close = getattr(frames, "close", None)
                if close:
                    close()
            probe.episodes.append(item)
    except D4DError as e:
        probe.error = str(e)
    return probe


# ----- encode ----------------------------------------------------------------------------------------------


class FragmentWriter(EpisodeWriter):
    """An EpisodeWriter that never commits: it encodes episodes with given ids into uncommitted fragments.

    The worker's half of a Ray ingest; no lock (the driver holds the writer lock), and
    ``row_offset`` in the returned episode rows is relative (the driver sets the real one).
    """

    def __init__(self, ds: Dataset, flush_bytes: int = FLUSH_BYTES) -> None:
        # one CPU per task (Ray's reservation): encode on the task's own thread, as many tasks share a node
        super().__init__(ds, purpose="ray ingest worker", flush_bytes=flush_bytes, encode_threads=1)
        self._next_row = 0
        self._frames = TableBuffer(ds.table_uri("frames"), FRAMES_SCHEMA)
        self._ann = {}
        self._ann_entries = {}

    def __enter__(self):  # pragma: no cover - misuse guard
        raise TypeError("FragmentWriter is not a context manager: it never commits")

    def add_as(self, episode: Any, eid: int) -> int:
        """Encode one episode under the id the driver reserved for it."""
        self._next_episode = eid
        return self.add(episode)

    def take(self) -> tuple[list[dict], list, dict[str, tuple[dict, list]]]:
        """Episode rows, frames fragments, and per source annotation (entry, fragments), in id order."""
        rows, self._episode_rows = self._episode_rows, []
        anns = {name: (self._ann_entries[name], buf.take()) for name, buf in self._ann.items()}
        return rows, self._frames.take(), anns


@dataclass
class UnitResult:
    """What one encode task produced (metadata only: the data is in fragments)."""

    unit: int
    rows: list[dict] = field(default_factory=list)
    frames: list = field(default_factory=list)
    annotations: dict[str, tuple[dict, list]] = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)
    pid: int = 0
    rss_growth_mb: float = 0.0  # the task's peak RSS over its RSS at start


def ingest_unit_task(
    ds_uri: str,
    unit: int,
    uri: str,
    kind: str,
    strict: bool,
    options: dict,
    picks: list[tuple[int, int]],
    flush_bytes: int,
) -> UnitResult:
    """Ray task: encode the episodes at positions `picks` ((index in the source, id) pairs) of one input."""
    out = UnitResult(unit, pid=os.getpid())
    start = task_memory_start()
    want = dict(picks)
    last = max(want)
    try:
        w = FragmentWriter(Dataset.open(ds_uri), flush_bytes)
        src = resolve_source(uri, kind, strict=strict, **options)
        for k, ep in enumerate(src.episodes()):
            if k in want:
                try:
                    w.add_as(ep, want[k])
                except D4DError as e:
                    out.failures.append(str(e))
                    if strict:
                        break
            if k >= last:
                break
        out.rows, out.frames, out.annotations = w.take()
    except D4DError as e:
        out.rows, out.frames, out.annotations = [], [], {}
        out.failures.append(str(e))
    out.rss_growth_mb = task_memory_peak() - start
    return out


# ----- the driver --------------------------------------------------------------------------------------------


@dataclass
class Unit:
    """A chunk of one input's episodes, with the ids reserved for them."""

    number: int
    input: int
    uri: str
    picks: list[tuple[int, int]]


@dataclass
class RayIngestResult(IngestResult):
    """An ingest's result plus what the Ray workers did."""

    commits: int = 0
    workers: dict[int, int] = field(default_factory=dict)  # pid -> episodes encoded
    task_rss_growth_mb: float = 0.0  # the largest memory growth of one encode task

    def to_dict(self) -> dict[str, Any]:
        return {
            **super().to_dict(),
            "engine": "ray",
            "commits": self.commits,
            "workers": {str(k): v for k, v in self.workers.items()},
            "task_rss_growth_mb": round(self.task_rss_growth_mb, 1),
        }


def ingest_ray(
    uris: Iterable[str],
    into: str,
    kind: str = "auto",
    force: bool = False,
    strict: bool = False,
    columns: dict[str, dict] | None = None,
    wait_s: float = 0.0,
    progress: bool = True,
    *,
    address: str | None = None,
    workers: int | None = None,
    episodes_per_task: int | None = None,
    commit_every: int = 8,
    commit_seconds: float = 60.0,
    flush_bytes: int = FLUSH_BYTES,
    max_retries: int = DEFAULT_MAX_RETRIES,
    **options: Any,
) -> RayIngestResult:
    """:func:`datasets4d.ingest` on a Ray cluster: same episodes, same ids, same rows.

    workers: encode tasks at once (default: the cluster's CPUs); episodes_per_task: how
    many of a multi-episode input's episodes one task encodes (default: the input split
    over twice the workers); commit_every: episodes per commit (at most; the driver also
    commits after `commit_seconds`).
    """
    uris = list(uris)
    for u in uris:  # bad URIs fail before anything is created, as locally
        resolve_source(u, kind, strict=strict, **options)
    result = RayIngestResult()
    with cluster(address) as ray:  # an unreachable cluster fails before the dataset is created
        try:
            ds = Dataset.open(into)
            if columns:
                Dataset.create(into, columns=columns, exist_ok=True)
        except DatasetNotFound:
            ds = Dataset.create(into, columns=columns)
        with storage.lock(ds.uri, "writer", f"ingest (ray) {', '.join(uris)[:200]}", wait_s=wait_s):
            _ingest_locked(
                ray,
                ds.reopen(),
                uris,
                kind,
                force,
                strict,
                options,
                result,
                workers,
                episodes_per_task,
                commit_every,
                commit_seconds,
                flush_bytes,
                max_retries,
                progress,
            )
    final = Dataset.open(into)
    result.frames = sum(final.episode_info(e).num_frames for e in result.added)
    return result


def _ingest_locked(
    ray,
    ds: Dataset,
    uris: list[str],
    kind: str,
    force: bool,
    strict: bool,
    options: dict,
    result: RayIngestResult,
    workers: int | None,
    episodes_per_task: int | None,
    commit_every: int,
    commit_seconds: float,
    flush_bytes: int,
    max_retries: int,
    progress: bool,
) -> None:
    """Probe, reserve ids, encode and commit, holding the dataset's writer lock."""
    slots = max(1, int(workers or cluster_resources(ray)["CPU"] or 1))
    probe = ray.remote(probe_input_task).options(num_cpus=1, max_retries=max_retries)
    probes = _gather(ray, [probe.remote(u, kind, strict, options) for u in uris], uris)
    units, planned, stop_error = _reserve(ds, probes, force, strict, result, slots, episodes_per_task)
    _run_units(
        ray,
        ds,
        units,
        planned,
        result,
        kind,
        strict,
        options,
        slots,
        commit_every,
        commit_seconds,
        flush_bytes,
        max_retries,
        progress,
    )
    if stop_error:
        raise D4DError(stop_error)


def _gather(ray, refs: list, uris: list[str]) -> list[Probe]:
    out = []
    for ref, uri in zip(refs, uris):
        try:
            out.append(ray.get(ref))
        except ray.exceptions.RayError as e:
            out.append(Probe(uri, error=f"{uri}: Ray worker failed while listing episodes: {ray_error_message(e)}"))
    return out


def _reserve(
    ds: Dataset,
    probes: list[Probe],
    force: bool,
    strict: bool,
    result: RayIngestResult,
    slots: int,
    per_task: int | None,
) -> tuple[list[Unit], int, str]:
    """Number the episodes in input order (skipping duplicates and unreadable ones) and cut them into units."""
    known = set(ds.episodes_table()["source_checksum"].to_pylist())
    next_id = max(ds.episode_ids(), default=-1) + 1
    units: list[Unit] = []
    planned = 0
    for i, probe in enumerate(probes):
        picks: list[tuple[int, int]] = []
        for k, ep in enumerate(probe.episodes):
            if not force and ep.checksum and ep.checksum in known:
                result.skipped_duplicates += 1
                continue
            if ep.error:
                if strict:  # as locally: nothing of the failing input, the inputs before it complete
                    return units, planned, ep.error
                result.failures.append(ep.error)
                log.warning("skipped: %s", ep.error)
                continue
            picks.append((k, next_id))
            next_id += 1
            known.add(ep.checksum)
        if probe.error and strict:
            return units, planned, probe.error
        units = _cut(units, i, probe.uri, picks, slots, per_task)
        planned += len(picks)
        if probe.error:
            result.failures.append(probe.error)
            log.warning("skipped: %s", probe.error)
    return units, planned, ""


def _cut(
    units: list[Unit], i: int, uri: str, picks: list[tuple[int, int]], slots: int, per_task: int | None
) -> list[Unit]:
    size = per_task or max(1, math.ceil(len(picks) / (2 * slots)))
    for s in range(0, len(picks), size):
        units.append(Unit(len(units), i, uri, picks[s : s + size]))
    return units


def _run_units(
    ray,
    ds: Dataset,
    units: list[Unit],
    planned: int,
    result: RayIngestResult,
    kind: str,
    strict: bool,
    options: dict,
    slots: int,
    commit_every: int,
    commit_seconds: float,
    flush_bytes: int,
    max_retries: int,
    progress: bool,
) -> None:
    """Encode the units on the cluster and commit their results in unit (= id) order."""
    from tqdm import tqdm

    if not units:
        return
    task = ray.remote(ingest_unit_task).options(num_cpus=1, max_retries=max_retries)
    ready: dict[int, UnitResult] = {}
    state = {"next": 0, "last_commit": time.monotonic(), "next_row": ds.num_rows, "ds": ds}
    bar = tqdm(
        total=planned, desc=f"ingest (ray x{slots})", unit="ep", disable=None if progress else True, dynamic_ncols=True
    )

    def submit(_, u: Unit):
        return task.remote(ds.uri, u.number, u.uri, kind, strict, options, u.picks, flush_bytes)

    def prefix() -> list[UnitResult]:
        out = []
        while state["next"] in ready:
            out.append(ready.pop(state["next"]))
            state["next"] += 1
        return out

    waiting: list[UnitResult] = []  # a ready prefix not committed yet (batched up to commit_every episodes)

    def whole_inputs(results: list[UnitResult]) -> int:
        """Length of the head of `results` that ends with an input's last unit (strict commits whole inputs)."""
        n = 0
        for j, r in enumerate(results):
            if r.unit + 1 == len(units) or units[r.unit + 1].input != units[r.unit].input:
                n = j + 1
        return n

    def commit(force_now: bool) -> None:
        waiting.extend(prefix())
        n = sum(len(r.rows) for r in waiting)
        if waiting and (force_now or n >= commit_every or time.monotonic() - state["last_commit"] > commit_seconds):
            cut = whole_inputs(waiting) if strict else len(waiting)
            _commit(state, waiting[:cut], result)
            del waiting[:cut]
            state["last_commit"] = time.monotonic()

    try:
        for unit, res, err in bounded_map(
            ray, submit, units, [None] * slots, 1, may_submit=lambda u: u.number - state["next"] < 4 * slots
        ):
            if err is not None:
                res = UnitResult(
                    unit.number,
                    failures=[f"{unit.uri}: Ray worker failed after {max_retries} retries: {ray_error_message(err)}"],
                )
            for msg in res.failures:
                log.warning("skipped: %s", msg)
            result.failures += res.failures
            if res.pid:
                result.workers[res.pid] = result.workers.get(res.pid, 0) + len(res.rows)
                result.task_rss_growth_mb = max(result.task_rss_growth_mb, res.rss_growth_mb)
            ready[unit.number] = res
            bar.update(len(unit.picks))
            if strict and res.failures:  # as locally: the finished inputs before this one, nothing of it
                waiting.extend(prefix())
                _commit(
                    state, [r for r in waiting[: whole_inputs(waiting)] if units[r.unit].input < unit.input], result
                )
                raise D4DError(res.failures[0])
            commit(force_now=False)
        commit(force_now=True)
    finally:
        bar.close()


def _commit(state: dict, results: list[UnitResult], result: RayIngestResult) -> None:
    """One atomic commit of the units' episodes: frames, episodes (row offsets set here) and annotations."""
    ds: Dataset = state["ds"]
    rows: list[dict] = []
    frames: list = []
    anns: dict[str, tuple[dict, list]] = {}
    next_row = state["next_row"]
    for r in results:
        frames += r.frames
        for row in r.rows:
            rows.append({**row, "row_offset": next_row})
            next_row += row["num_frames"] * len(row["cameras"])
        for name, (entry, frags) in r.annotations.items():
            anns.setdefault(name, (entry, []))[1].extend(frags)
    if not rows:
        return
    episode_frags = write_fragments(
        pa.Table.from_pylist(rows, schema=EPISODES_SCHEMA),
        ds.table_uri("episodes"),
        schema=EPISODES_SCHEMA,
        storage_options=storage.storage_options(),
    )
    appends = {"frames": (FRAMES_SCHEMA, frames), "episodes": (EPISODES_SCHEMA, episode_frags)}
    for name, (entry, frags) in anns.items():
        appends[name] = (annotation_table_schema(entry), frags)

    def update(card: dict, versions: dict[str, int]) -> None:  # as EpisodeWriter.commit
        card["tables"]["frames"] = versions["frames"]
        card["tables"]["episodes"] = versions["episodes"]
        for name, (entry, _) in anns.items():
            merged = {**entry, **{k: v for k, v in card["annotations"].get(name, {}).items() if k == "provenance"}}
            merged["version"] = versions[name]
            card["annotations"][name] = merged

    ids = [r["episode"] for r in rows]
    card = commit_tables(ds.uri, appends, update, "ingest", {"episodes": ids, "engine": "ray"})
    state["next_row"] = next_row
    state["ds"] = Dataset(ds.uri, card)
    result.added += ids
    result.commits += 1
