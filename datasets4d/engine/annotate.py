"""The local annotation engine: plan, run and commit annotator plugins with provenance.

* **plan**: instantiate the requested annotators, resolve their inputs (``depth=auto`` ->
  the frames' depth or a depth annotation; a missing flow adds ``flow.dis``), order them
  (scene flow after depth and flow) and name each result: ``NAME`` or ``NAME@LABEL``; a
  parameter set that differs from the stored one gets a new name beside it.
* **per episode**: :func:`annotate_episode` is a pure function of (dataset, episode,
  plugin, parameters) that reads windows, runs the plugin and encodes its rows; it runs
  in any process (a local pool here, Ray workers elsewhere).
* **commit**: finished episodes' rows go to uncommitted Lance fragments; every few
  episodes one atomic commit appends them to ``annotations/NAME.lance`` and a summary row
  per episode to the ``summaries`` table, and replaces the card. Episodes already in the
  table are skipped on the next run (resumption); failures are recorded per episode.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from functools import partial
from typing import Any, Callable

import numpy as np
import pyarrow as pa

from datasets4d.codecs import from_spec
from datasets4d.core.dataset import Dataset, annotation_table_schema, code_version, now_iso
from datasets4d.errors import D4DError
from datasets4d.format import storage
from datasets4d.format.schema import SUMMARIES_TABLE
from datasets4d.summaries.summary import summarize_annotation

log = logging.getLogger("datasets4d.engine.annotate")

SUMMARY_SCHEMA = pa.schema(
    [
        pa.field("episode", pa.int64(), nullable=False),
        pa.field("annotation", pa.string(), nullable=False),
        pa.field("summary", pa.string()),
    ]
)
#: Annotator that produces a kind when a plan needs it and nothing provides it.
DEFAULT_PRODUCERS = {"flow": "flow.dis", "sceneflow": "sceneflow"}
#: Spatial stride of the arrays handed to summarize_annotation (bounded memory; summaries are statistics).
SUMMARY_STRIDE = 4
FLUSH_BYTES = 32 << 20


# ----- plan ------------------------------------------------------------------------------------


@dataclass(eq=False)
class Stage:
    """One annotator of a run: its instance, result name, hash and provenance."""

    annotator: Any  # annotators.base.Annotator
    name: str = ""
    param_hash: str = ""
    provenance: dict[str, Any] = field(default_factory=dict)
    skip_reason: str = ""  # the whole stage is skipped (e.g. no depth anywhere)
    auto_added: bool = False

    @property
    def plugin(self) -> str:
        return self.annotator.name

    def resolved_params(self) -> dict[str, Any]:
        """Parameters with every input resolved: what annotate_episode needs."""
        return {**self.annotator.p, **self.annotator.inputs}


def split_params(params: dict[str, Any], plugins: list[str]) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """Split ``{"flow.dis.preset": "fast", "device": "cpu"}`` into per-plugin and plain parameters."""
    per: dict[str, dict[str, Any]] = {}
    plain: dict[str, Any] = {}
    for key, value in params.items():
        owner, _, short = key.rpartition(".")
        if owner and owner in plugins:
            per.setdefault(owner, {})[short] = value
        elif owner and "." in owner:
            raise D4DError(f"parameter {key}: {owner} is not among the annotators of this run ({', '.join(plugins)})")
        else:
            plain[key] = value
    return per, plain


def plan(ds: Dataset, names: list[str], params: dict[str, Any] | None = None) -> list[Stage]:
    """Stages in run order for annotators `names` on `ds` (dependencies resolved and added)."""
    from annotators.base import AnnotatorError, SkipEpisode, get_annotator, load_annotators

    params = dict(params or {})
    installed = load_annotators()
    wanted = list(dict.fromkeys(names))
    for n in wanted:
        get_annotator(n)  # unknown names fail before anything runs
    per, plain = split_params(params, list(installed))
    used_plain: set[str] = set()

    def make(plugin: str) -> Stage:
        cls = installed[plugin]
        known = set(cls.params) | set(cls.sources)
        mine = {k: v for k, v in plain.items() if k in known}
        used_plain.update(mine)
        return Stage(cls(**{**mine, **per.get(plugin, {})}))

    stages = {n: make(n) for n in wanted}
    order: list[Stage] = []
    visiting: set[str] = set()
    episodes = ds.episodes()

    def resolve(plugin: str) -> Stage:
        stage = stages[plugin]
        if stage in order or plugin in visiting:
            return stage
        visiting.add(plugin)
        ann = stage.annotator
        for key, src in ann.sources.items():
            value = ann.p[key]
            try:
                ann.inputs[key] = _resolve_input(
                    ds, episodes, plugin, key, src, value, stages, resolve, make, installed, visiting
                )
            except _Unavailable as e:
                stage.skip_reason = str(e)
                break
        if not stage.skip_reason:
            try:
                ann.check_dataset(episodes)
            except SkipEpisode as e:
                stage.skip_reason = f"{plugin}: skipped: {e}"
        if not stage.skip_reason:
            _name_stage(ds, stage, [s.name for s in order])
        visiting.discard(plugin)
        order.append(stage)
        return stage

    for n in wanted:
        resolve(n)
    order = _drop_unused(order)
    stray = sorted(set(per) - {s.plugin for s in order})
    if stray:
        raise AnnotatorError(f"parameters for {', '.join(stray)}, which this run does not include; add it to --with")
    unused = set(plain) - used_plain
    if unused:
        run = ", ".join(s.plugin for s in order)
        raise AnnotatorError(f"parameter(s) {', '.join(sorted(unused))} match no annotator of this run ({run})")
    return order


def _drop_unused(order: list[Stage]) -> list[Stage]:
    """Remove added dependencies that no runnable stage reads (their consumer was skipped)."""
    while True:
        used = {v for s in order if not s.skip_reason for v in s.annotator.inputs.values()}
        unused = [s for s in order if s.auto_added and (s.skip_reason or s.name not in used)]
        if not unused:
            return order
        order = [s for s in order if s not in unused]


class _Unavailable(Exception):
    """A required input exists nowhere: the stage is skipped with this message."""


def _resolve_input(ds, episodes, plugin, key, src, value, stages, resolve, make, installed, visiting) -> str:
    from annotators.base import FRAMES_KINDS, SOURCE_AUTO, SOURCE_FRAMES, SOURCE_NONE, AnnotatorError

    flag = {"depth": "has_depth", "pose": "has_pose"}.get(src.kind)
    frames_have = bool(flag) and any(e.get(flag) for e in episodes)
    if value == SOURCE_NONE:
        if src.required:
            raise AnnotatorError(f"{plugin}: {key} is required (auto, frames or an annotation name)")
        return SOURCE_NONE
    if value == SOURCE_FRAMES:
        if src.kind not in FRAMES_KINDS:
            raise AnnotatorError(f"{plugin}: {key}=frames: the frames table holds no {src.kind}; name an annotation")
        if not frames_have:
            raise _Unavailable(f"{plugin}: skipped: {ds.uri} has no {src.kind} in its frames ({key}=frames)")
        return SOURCE_FRAMES
    if value != SOURCE_AUTO:
        for stage in stages.values():
            if stage.name == value or (stage.plugin == value and stage.annotator.kind == src.kind):
                return resolve(stage.plugin).name
        entry = ds.annotations().get(value)
        if entry is None and value in installed:  # a plugin name: run it (a no-op when its result exists)
            stages[value] = make(value)
            stages[value].auto_added = True
            dep = resolve(value)
            if dep.skip_reason:
                raise _Unavailable(f"{plugin}: skipped: {dep.skip_reason}")
            return dep.name
        if entry is None:
            known = ", ".join(sorted(ds.annotations())) or "none"
            raise AnnotatorError(f"{plugin}: {key}={value}: no such annotation in {ds.uri} (has: {known})")
        if entry.get("kind") != src.kind or src.column not in entry.get("columns", {}):
            raise AnnotatorError(
                f"{plugin}: {key}={value} is a {entry.get('kind')} annotation with columns "
                f"{sorted(entry.get('columns', {}))}; need {src.kind} with column {src.column!r}"
            )
        return value
    # auto: this run's producer > the frames' own > the newest stored annotation > a default producer
    for stage in list(stages.values()):
        if stage.annotator.kind == src.kind and stage.plugin != plugin and stage.plugin not in visiting:
            dep = resolve(stage.plugin)
            if not dep.skip_reason and src.column in dep.annotator.output_columns():
                return dep.name
    if frames_have:
        return SOURCE_FRAMES
    stored = [
        (e.get("provenance", {}).get("time", ""), n)
        for n, e in ds.annotations().items()
        if e.get("kind") == src.kind and src.column in e.get("columns", {})
    ]
    if stored:
        return max(stored)[1]
    producer = DEFAULT_PRODUCERS.get(src.kind)
    if producer and producer != plugin and src.required:
        if producer not in stages:
            stages[producer] = make(producer)
            stages[producer].auto_added = True
        dep = resolve(producer)
        if dep.skip_reason:
            raise _Unavailable(dep.skip_reason)
        if src.column not in dep.annotator.output_columns():
            raise _Unavailable(
                f"{plugin}: skipped: {dep.plugin} cannot give {src.column!r} here "
                f"(object motion needs camera poses: none in the frames; add pose.kissicp)"
            )
        return dep.name
    if not src.required:
        return SOURCE_NONE
    hint = {"depth": "depth.stereo or depth.mono", "pose": "pose.kissicp"}.get(src.kind, f"a {src.kind} annotator")
    raise _Unavailable(
        f"{plugin}: skipped: {ds.uri} has no {src.kind} (none in its frames, no {src.kind} annotation); "
        f"add {hint} first, e.g. --with {hint.split()[0]},{plugin}"
    )


def _name_stage(ds: Dataset, stage: Stage, taken: list[str]) -> None:
    """Give the stage its annotation name, hash and provenance (a new name if parameters differ)."""
    from annotators.base import param_hash

    ann = stage.annotator
    model = ann.model_info()
    stage.param_hash = param_hash(
        {
            "plugin": ann.name,
            "version": ann.version,
            "params": stage.resolved_params(),
            "weights_sha256": model.get("weights_sha256"),
            "columns": ann.output_columns(),
        }
    )
    label = ann.variant_label()
    base = ann.name if label is None else f"{ann.name}@{label}"
    candidates = [base, f"{base}-{stage.param_hash[:6]}" if "@" in base else f"{base}@{stage.param_hash[:8]}"]
    existing = ds.annotations()
    for name in candidates:
        entry = existing.get(name)
        if name in taken:
            continue
        if entry is None or entry.get("provenance", {}).get("param_hash") == stage.param_hash:
            stage.name = name
            break
    else:
        stage.name = f"{ann.name}@{stage.param_hash}"
    stage.provenance = {
        "plugin": ann.name,
        "version": ann.version,
        "parameters": ann.user_params(),
        "inputs": dict(ann.inputs),
        "param_hash": stage.param_hash,
        **model,
        "time": now_iso(),
        "code_version": code_version(),
        "engine": "local",
    }


# ----- the per-episode work (pure: reads the dataset, writes nothing) ----------------------------


@dataclass
class EpisodeOutput:
    """What annotating one episode produced: rows (or fragments), a summary, or why not."""

    episode: int
    status: str  # "done", "failed" or "skipped"
    message: str = ""
    rows: list[dict] = field(default_factory=list)  # encoded rows, when no sink was given
    fragments: list = field(default_factory=list)  # uncommitted Lance fragments (engine workers)
    summary: dict[str, Any] | None = None
    frames: int = 0
    seconds: float = 0.0


_INSTANCES: dict[tuple[str, str], Any] = {}
_DATASETS: dict[tuple[str, int], Dataset] = {}


def get_instance(plugin: str, params: dict[str, Any]) -> Any:
    """The annotator for (plugin, params), cached per process so models load once."""
    from annotators.base import get_annotator

    key = (plugin, json.dumps(params, sort_keys=True, default=str))
    if key not in _INSTANCES:
        _INSTANCES[key] = get_annotator(plugin)(**params)  # set up on first use, after the episode checks
    return _INSTANCES[key]


def _dataset(uri: str, commit: int | None) -> Dataset:
    key = (uri, -1 if commit is None else commit)
    if key not in _DATASETS:
        ds = Dataset.open(uri)
        _DATASETS.clear()  # one view per process is enough
        _DATASETS[key] = ds
    return _DATASETS[key]


def annotate_episode(
    dataset_uri: str,
    episode: int,
    annotator: str | Any,
    params: dict[str, Any] | None = None,
    *,
    sink: Callable[[dict, int], None] | None = None,
    ds: Dataset | None = None,
) -> EpisodeOutput:
    """Annotate one episode with one plugin; returns its encoded rows and summary, never raises.

    `params` must hold resolved inputs (``depth=frames`` or an annotation name, not ``auto``;
    :func:`plan` resolves them). Rows go to `sink(row, nbytes)` when given (bounded memory),
    else into the result. Status ``skipped`` (SkipEpisode) or ``failed`` carries the message.
    """
    from annotators.base import SkipEpisode

    t0 = time.perf_counter()
    out = EpisodeOutput(episode=int(episode), status="done")
    try:
        ds = ds or _dataset(storage.normalize(dataset_uri), None)
        ann = annotator if not isinstance(annotator, str) else get_instance(annotator, dict(params or {}))
        unresolved = [k for k, v in ann.inputs.items() if v == "auto"]
        if unresolved:
            raise D4DError(f"{ann.name}: inputs {unresolved} are unresolved (use datasets4d.annotate.plan)")
        row = next((r for r in ds.episodes() if r["episode"] == episode), None)
        if row is None:
            raise D4DError(f"{ds.uri}: no episode {episode}")
        sources = [v for k, v in ann.inputs.items() if v not in ("frames", "none") and ann.sources[k].required]
        pairs = {v: set(ds.annotation_index(v)) for v in set(ann.inputs.values()) - {"frames", "none"}}
        ann.check_episode(row, {v: {e for e, _ in p} for v, p in pairs.items()})
        # a camera is annotated only where every required annotation input covers it (e.g. stereo depth: left only)
        cameras = [c for c in ann.target_cameras(row) if all((episode, c) in pairs[v] for v in sources)]
        if not cameras:
            raise SkipEpisode(f"episode {episode}: {', '.join(sources)} cover(s) none of its cameras")
        if not getattr(ann, "_ready", False):
            ann.setup()
            ann._ready = True
        codecs = {c: from_spec(s) for c, s in ann.output_columns().items()}
        summary_frames: list[dict[str, np.ndarray]] = []
        rows: list[dict] = []
        emit = sink or (lambda r, n: rows.append(r))
        for camera in cameras:
            absent = {
                k for k, v in ann.inputs.items() if v in pairs and (episode, camera) not in pairs[v]
            }  # optional ones
            out.frames += _annotate_camera(ds, ann, row, camera, codecs, emit, summary_frames, absent)
        out.rows = rows
        out.summary = summarize_annotation(ann.kind, summary_frames)
    except SkipEpisode as e:
        out.status, out.message = "skipped", str(e)
    except Exception as e:  # one episode's failure must not stop the run
        out.status = "failed"
        first = str(e).splitlines()[0] if str(e) else ""
        out.message = (
            f"episode {episode}: {type(e).__name__}: {first}"
            if not isinstance(e, D4DError)
            else f"episode {episode}: {first}"
        )
        log.debug("episode %s failed", episode, exc_info=True)
    out.seconds = time.perf_counter() - t0
    return out


def _annotate_camera(ds, ann, row, camera, codecs, emit, summary_frames, absent=frozenset()) -> int:
    from annotators.base import EpisodeContext

    n = int(row["num_frames"])
    reads = {k: v for k, v in ann.reads(row, camera).items() if k not in absent}
    by_cam: dict[str, list[tuple[str, str]]] = {}
    for key, (cam, col) in reads.items():
        by_cam.setdefault(cam, []).append((key, col))
    step = max(1, int(ann.batch_size))
    ann.begin(EpisodeContext(row, camera, 0, 0, n))
    for start in range(0, n, step):
        count = min(step, n - start)
        length = count + min(ann.window - 1, n - start - count)
        batch: dict[str, np.ndarray] = {}
        for cam, items in by_cam.items():
            win = ds.read_window(row["episode"], cam, start, length, [c for _, c in items])
            for key, col in items:
                batch[key] = win[col]
        ctx = EpisodeContext(row, camera, start, count, n)
        res = ann.process(batch, ctx)
        for col in codecs:
            if col not in res or len(res[col]) != count:
                got = "missing" if col not in res else f"{len(res[col])} frames"
                raise D4DError(f"{ann.name} returned {got} for column {col!r}, expected {count} frames")
        for i in range(count):
            r = {"episode": int(row["episode"]), "camera": camera, "frame": start + i}
            nbytes = 0
            for col, codec in codecs.items():
                r[col] = codec.encode(res[col][i])
                nbytes += len(r[col])
            emit(r, nbytes)
            summary_frames.append({c: _thin(res[c][i]) for c in codecs})
    ann.end(EpisodeContext(row, camera, n, 0, n))
    return n


def _thin(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    return a[::SUMMARY_STRIDE, ::SUMMARY_STRIDE].copy() if a.ndim >= 2 and min(a.shape[:2]) >= 16 else a


def _work(
    uri: str, commit: int, episode: int, plugin: str, params: dict, table_uri: str, schema: pa.Schema
) -> EpisodeOutput:
    """Engine worker: annotate one episode and write its rows to uncommitted fragments."""
    from datasets4d.core.writer import TableBuffer

    buf = TableBuffer(table_uri, schema)

    def sink(row: dict, nbytes: int) -> None:
        buf.add(row, nbytes)
        if buf.nbytes > FLUSH_BYTES:
            buf.flush()

    out = annotate_episode(uri, episode, plugin, params, sink=sink, ds=_dataset(uri, commit))
    if out.status == "done":
        try:
            buf.end_episode()
            out.fragments = buf.take()
        except Exception as e:
            out.status, out.message = "failed", f"episode {episode}: cannot write fragments ({str(e).splitlines()[0]})"
    else:
        buf.abort_episode()
    return out


# ----- running and committing ---------------------------------------------------------------------


@dataclass
class StageReport:
    """What one stage of a run did."""

    plugin: str
    name: str
    done: list[int] = field(default_factory=list)
    failed: dict[int, str] = field(default_factory=dict)
    skipped: dict[int, str] = field(default_factory=dict)
    already: int = 0  # episodes found annotated from an earlier run
    message: str = ""  # why the whole stage was skipped, or that it was a no-op
    frames: int = 0
    seconds: float = 0.0
    commits: int = 0

    def record(self, out: "EpisodeOutput") -> None:
        """Count one episode's outcome (done, failed or skipped)."""
        if out.status == "done":
            self.done.append(out.episode)
            self.frames += out.frames
        elif out.status == "failed":
            self.failed[out.episode] = out.message
            log.warning("%s: %s", self.name, out.message)
        else:
            self.skipped[out.episode] = out.message

    def to_dict(self) -> dict[str, Any]:
        return {
            "plugin": self.plugin,
            "name": self.name,
            "done": self.done,
            "already": self.already,
            "failed": {str(k): v for k, v in self.failed.items()},
            "skipped": {str(k): v for k, v in self.skipped.items()},
            "message": self.message,
            "frames": self.frames,
            "seconds": round(self.seconds, 3),
            "frames_per_s": round(self.frames / self.seconds, 3) if self.seconds else None,
            "commits": self.commits,
        }


def annotate(
    uri: str,
    names: list[str],
    params: dict[str, Any] | None = None,
    workers: int = 1,
    progress: bool = True,
    commit_every: int = 8,
    commit_seconds: float = 60.0,
    episodes: list[int] | None = None,
) -> list[StageReport]:
    """Run annotators `names` over the dataset at `uri`; returns one report per stage.

    Resumable and idempotent: episodes already in an annotation are skipped, so a re-run
    with the same parameters does nothing and a killed run continues where it stopped.
    """
    ds = Dataset.open(uri)
    stages = plan(ds, list(names), params)
    reports = []
    for stage in stages:
        if stage.skip_reason:
            log.warning(stage.skip_reason)
            reports.append(StageReport(stage.plugin, "", message=stage.skip_reason))
            continue
        reports.append(run_stage(ds.uri, stage, workers, progress, commit_every, commit_seconds, episodes))
    return reports


def episodes_to_do(ds: Dataset, name: str, only: list[int] | None, rep: StageReport) -> list[int]:
    """Episodes of `ds` (of `only`, when given) not yet in annotation `name`; counts the covered ones in `rep`."""
    rows = ds.episodes()
    if only is not None:
        wanted = set(only)
        rows = [r for r in rows if r["episode"] in wanted]
    have = ds.annotated_episodes(name)
    rep.already = sum(r["episode"] in have for r in rows)
    todo = [int(r["episode"]) for r in rows if r["episode"] not in have]
    if not todo:
        rep.message = f"{name}: nothing to do ({rep.already} episodes already annotated)"
    return todo


def run_stage(
    uri: str,
    stage: Stage,
    workers: int = 1,
    progress: bool = True,
    commit_every: int = 8,
    commit_seconds: float = 60.0,
    only: list[int] | None = None,
) -> StageReport:
    """Annotate every episode not yet covered by `stage.name`, committing in batches."""
    from tqdm import tqdm

    rep = StageReport(stage.plugin, stage.name)
    t0 = time.perf_counter()
    with storage.lock(uri, f"annotate.{stage.name}", f"annotate {stage.name}", wait_s=0.0):
        ds = Dataset.open(uri)
        todo = episodes_to_do(ds, stage.name, only, rep)
        if not todo:
            return rep
        entry = _entry(stage, ds.annotations().get(stage.name))
        schema = annotation_table_schema(entry)
        table_uri = ds.table_uri(stage.name)
        params = stage.resolved_params()
        batch = CommitBatcher(uri, stage, entry, schema, rep, commit_every, commit_seconds)
        bar = tqdm(total=len(todo), desc=stage.name, unit="ep", disable=None if progress else True, dynamic_ncols=True)
        collect = partial(batch.add, bar=bar)
        try:
            args = (uri, ds.version)
            if workers <= 1:
                for e in todo:
                    collect(_work(*args, e, stage.plugin, params, table_uri, schema))
            else:
                with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
                    queue = list(todo)
                    running = set()
                    while queue or running:
                        while queue and len(running) < 2 * workers:  # bounded: a few episodes in flight
                            running.add(
                                pool.submit(_work, *args, queue.pop(0), stage.plugin, params, table_uri, schema)
                            )
                        finished, running = wait(running, return_when=FIRST_COMPLETED)
                        for f in finished:
                            collect(f.result())
            batch.flush()
        finally:
            bar.close()
            _INSTANCES.clear()  # models of this stage are not needed by the next one
    rep.seconds = time.perf_counter() - t0
    return rep


class CommitBatcher:
    """Collects episode outcomes of one stage and commits them every `commit_every` episodes or seconds.

    Shared by the local and the Ray engine, so both commit the same way.
    """

    def __init__(
        self,
        uri: str,
        stage: Stage,
        entry: dict,
        schema: pa.Schema,
        rep: StageReport,
        commit_every: int,
        commit_seconds: float,
    ) -> None:
        self.uri, self.stage, self.entry, self.schema, self.rep = uri, stage, entry, schema, rep
        self.commit_every, self.commit_seconds = commit_every, commit_seconds
        self.pending: list[EpisodeOutput] = []
        self.last_commit = time.monotonic()

    def add(self, out: EpisodeOutput, bar=None) -> None:
        """Record one episode's outcome; commit when the batch is full or old enough."""
        self.rep.record(out)
        self.pending.append(out)
        if bar is not None:
            bar.update()
            bar.set_postfix(failed=len(self.rep.failed), skipped=len(self.rep.skipped), refresh=False)
        if len(self.pending) >= self.commit_every or time.monotonic() - self.last_commit > self.commit_seconds:
            self.flush()

    def flush(self) -> None:
        """Commit what is pending (only skips and no annotation yet: nothing worth a table)."""
        news = (
            any(o.status != "skipped" for o in self.pending) or self.stage.name in Dataset.open(self.uri).annotations()
        )
        if self.pending and news:
            _commit(self.uri, self.stage, self.entry, self.schema, list(self.pending))
            self.rep.commits += 1
        self.pending.clear()
        self.last_commit = time.monotonic()


def _entry(stage: Stage, existing: dict | None) -> dict[str, Any]:
    """The card entry of the stage's annotation (the stored one, or a new one)."""
    if existing is not None:
        return existing
    return {
        "kind": stage.annotator.kind,
        "scope": "frame",
        "columns": stage.annotator.output_columns(),
        "provenance": stage.provenance,
        "failed": {},
        "skipped": {},
    }


def _commit(uri: str, stage: Stage, entry: dict, schema: pa.Schema, outs: list[EpisodeOutput]) -> None:
    """One atomic commit: the episodes' fragments, their summary rows and the card entry."""
    from datasets4d.core.writer import TableBuffer, commit_tables

    done = [o for o in outs if o.status == "done"]
    frags = [f for o in done for f in o.fragments]
    sbuf = TableBuffer(Dataset(uri, {"annotations": {}}).table_uri(SUMMARIES_TABLE), SUMMARY_SCHEMA)
    for o in done:
        sbuf.add(
            {"episode": o.episode, "annotation": stage.name, "summary": json.dumps(o.summary, default=_json_default)}, 0
        )
    sbuf.end_episode()
    appends = {stage.name: (schema, frags), SUMMARIES_TABLE: (SUMMARY_SCHEMA, sbuf.take())}

    def update(card: dict, versions: dict[str, int]) -> None:
        cur = card["annotations"].get(stage.name) or json.loads(json.dumps(entry))
        cur["version"] = versions[stage.name]
        failed = cur.setdefault("failed", {})
        skipped = cur.setdefault("skipped", {})
        for o in outs:
            key = str(o.episode)
            failed.pop(key, None)
            skipped.pop(key, None)
            if o.status == "failed":
                failed[key] = o.message
            elif o.status == "skipped":
                skipped[key] = o.message
        cur.setdefault("provenance", {})["last_run"] = now_iso()
        card["annotations"][stage.name] = cur
        card["tables"][SUMMARIES_TABLE] = versions[SUMMARIES_TABLE]

    detail = {"annotation": stage.name, "episodes": [o.episode for o in done]}
    commit_tables(uri, appends, update, "annotate", detail)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
