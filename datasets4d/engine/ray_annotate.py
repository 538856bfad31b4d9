"""The Ray engine: annotate a dataset's episodes on a Ray cluster; the driver commits.

The unit of work is one (annotator, episode): a Ray task (classic annotators) or a call
on a pool of actors (learned annotators: the model loads once per actor) runs the local
engine's own worker function, :func:`datasets4d.annotate._work`, which reads the episode's
windows from Lance, runs the plugin and writes its rows as *uncommitted* Lance fragments
next to the annotation table. Only fragment metadata and a small summary travel back.
The driver keeps the local engine's rules: the annotate lock per annotation, resumption
(episodes already in the table are skipped), and one atomic commit per batch of episodes
(:func:`datasets4d.annotate._commit` -> :func:`datasets4d.writer.commit_tables`).

Why Ray core tasks and actors rather than Ray Data's streaming executor: a worker reads
its own rows from Lance and returns a few hundred bytes, so there are no blocks to
stream; measured on the 2-core dev machine, a first Ray Data ``map`` cost 17-28 s of
start-up against ~2 s for plain tasks. Backpressure is explicit instead: at most
``workers`` tasks (or two calls per actor) are in flight, so neither the driver nor the
object store ever holds more than a few episodes' metadata, and each worker's memory is
bounded by its flush size (frames are decoded window by window, never whole episodes).

Faults: tasks are retried by Ray after a worker process dies (``max_retries``), actors
are restarted and their call retried (``max_restarts`` / ``max_task_retries``); a retried
episode rewrites its fragments, and the killed attempt's files stay unreferenced. A dead
driver commits nothing more: the dataset stays at its last commit and a re-run resumes.
"""

from __future__ import annotations

import logging
import os
import socket
import sys
import time
import warnings
from collections import deque
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

import pyarrow as pa

from datasets4d.core.dataset import Dataset, annotation_table_schema
from datasets4d.engine.annotate import StageReport
from datasets4d.errors import D4DError
from datasets4d.format import storage

log = logging.getLogger("datasets4d.engine.ray_annotate")

#: Environment variables forwarded to Ray workers: object-store credentials and Lance settings.
FORWARDED_ENV = (
    "AWS_ENDPOINT_URL",
    "AWS_ENDPOINT",
    "AWS_ACCESS_KEY_ID",
    "AWS_SECRET_ACCESS_KEY",
    "AWS_SESSION_TOKEN",
    "AWS_REGION",
    "AWS_DEFAULT_REGION",
    "GOOGLE_APPLICATION_CREDENTIALS",
    "AZURE_STORAGE_ACCOUNT_NAME",
    "AZURE_STORAGE_ACCOUNT_KEY",
    "LANCE_LOG",
    "HF_HUB_OFFLINE",
    "TRANSFORMERS_OFFLINE",
)
DEFAULT_MAX_RETRIES = 3
CALLS_PER_ACTOR = 2  # one running, one queued: the actor never waits for the driver


# ----- the cluster ---------------------------------------------------------------------------------


#: Settings for a cluster this process starts itself, read by Ray from the environment (the raylet
#: inherits it). RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 (read at import): listen on 127.0.0.1 only, Ray's
#: single-machine mode, as Ray has no authentication. RAY_kill_idle_workers_interval_ms=0: the raylet
#: does not retire idle workers during a run; a worker exiting gracefully can hang for minutes with
#: gRPC's thread-pool "lifeguard" thread spinning at 100 % CPU (seen here: two such workers starved a
#: 2-core machine; gRPC fixed the busy loop upstream, grpc/grpc#39258), and idle workers are reused anyway.
LOCAL_CLUSTER_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_kill_idle_workers_interval_ms": "0"}


def _import_ray(local: bool = False):
    """Import Ray; for a cluster this process starts itself, set up as LOCAL_CLUSTER_ENV says."""
    if local and "ray" not in sys.modules:
        for k, v in LOCAL_CLUSTER_ENV.items():
            os.environ.setdefault(k, v)
    try:
        import ray
    except ImportError:  # pragma: no cover - ray is a dependency; a trimmed install may lack it
        raise D4DError("--engine ray needs Ray: pip install 'ray[data]'") from None
    return ray


@contextmanager
def cluster(address: str | None = None, num_cpus: int | None = None, num_gpus: int | None = None) -> Iterator[Any]:
    """Use the Ray cluster this process is connected to, or connect to `address`, or start a local one.

    A cluster started or connected here is shut down (disconnected) on exit; one that was
    already initialised (e.g. by a test fixture or a notebook) is left running.
    """
    ray = _import_ray(local=address is None)
    if ray.is_initialized():
        yield ray
        return
    env = {k: os.environ[k] for k in FORWARDED_ENV if os.environ.get(k)}
    kwargs: dict[str, Any] = {"logging_level": logging.WARNING, "runtime_env": {"env_vars": env} if env else None}
    if address:
        _check_reachable(address)
        kwargs["address"] = address
    else:
        kwargs.update(num_cpus=num_cpus, num_gpus=num_gpus, include_dashboard=False)
    try:
        with (
            warnings.catch_warnings()
        ):  # Ray starts its daemons with fork+exec, which lance's fork hook flags needlessly
            warnings.filterwarnings("ignore", message="lance is not fork-safe")
            ray.init(**kwargs)
    except ConnectionError as e:
        raise D4DError(f"cannot connect to the Ray cluster at {address}: {str(e).splitlines()[0]}") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Fail fast on a ``host:port`` nobody listens on (Ray itself retries such an address for ever)."""
    host, sep, port = address.rpartition(":")
    if "://" in address or not sep or not port.isdigit():
        return  # "auto", ray://... : Ray resolves those itself
    try:
        socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise D4DError(
            f"cannot reach the Ray cluster at {address} ({e.strerror or e}); start one with "
            f"`ray start --head` and pass the address it prints"
        ) from None


def cluster_resources(ray) -> dict[str, float]:
    """CPUs and GPUs of the connected cluster."""
    res = ray.cluster_resources()
    return {"CPU": float(res.get("CPU", 0)), "GPU": float(res.get("GPU", 0))}


# ----- resources per annotator ------------------------------------------------------------------------


@dataclass
class Resources:
    """What one worker of an annotator asks Ray for, and whether it is a long-lived actor."""

    num_cpus: float = 1.0
    num_gpus: float = 0.0
    memory: int | None = None  # bytes, for Ray's scheduler (None: no reservation)
    actor: bool = False  # learned models: load once per actor, not once per task

    def ray_options(self) -> dict[str, Any]:
        opts: dict[str, Any] = {"num_cpus": self.num_cpus, "num_gpus": self.num_gpus}
        if self.memory:
            opts["memory"] = int(self.memory)
        return opts


def _flag(value: Any) -> bool:
    if isinstance(value, str):
        if value.strip().lower() not in ("1", "true", "yes", "0", "false", "no"):
            raise ValueError(value)
        return value.strip().lower() in ("1", "true", "yes")
    return bool(value)


RESOURCE_TYPES: dict[str, Callable[[Any], Any]] = {"num_cpus": float, "num_gpus": float, "memory": int, "actor": _flag}


def stage_resources(
    annotator: Any, overrides: dict[str, Any] | None = None, available: dict[str, float] | None = None
) -> Resources:
    """Resources of one annotator's workers.

    In order: defaults (1 CPU; learned annotators, those with a ``weights_param``, run as
    actors and take 1 GPU when their ``device`` is ``cuda*``, or ``auto`` on a cluster with
    GPUs), then the plugin's own ``resources`` class attribute when it declares one
    (keys num_cpus, num_gpus, memory, actor), then `overrides`.
    """
    learned = bool(getattr(annotator, "weights_param", None))
    res = Resources(actor=learned)
    device = str(getattr(annotator, "p", {}).get("device", "cpu"))
    gpus = (available or {}).get("GPU", 0.0)
    if learned and (device.startswith("cuda") or (device == "auto" and gpus > 0)):
        res.num_gpus = 1.0
    for source in (getattr(annotator, "resources", None) or {}, overrides or {}):
        for key, value in source.items():
            if key not in RESOURCE_TYPES:
                raise D4DError(f"{annotator.name}: unknown Ray resource {key!r} (use {', '.join(RESOURCE_TYPES)})")
            try:
                setattr(res, key, RESOURCE_TYPES[key](value))
            except ValueError:
                raise D4DError(f"{annotator.name}: Ray resource {key}={value!r} is not a number") from None
    if available is not None:
        if res.num_gpus > gpus:
            raise D4DError(
                f"{annotator.name}: each worker needs {res.num_gpus:g} GPU(s) (device={device}); the Ray cluster "
                f"has {gpus:g}; pass --param {annotator.name}.device=cpu or add GPU nodes"
            )
        if res.num_cpus > available.get("CPU", 0.0):
            raise D4DError(
                f"{annotator.name}: each worker needs {res.num_cpus:g} CPUs; the Ray cluster has {available.get('CPU', 0):g}"
            )
    return res


def pool_size(res: Resources, available: dict[str, float], workers: int | None, todo: int) -> int:
    """How many tasks (or actors) run at once: `workers` if given, else as many as the cluster fits."""
    if workers is None:
        fits = [available.get("CPU", 0.0) / res.num_cpus] if res.num_cpus else []
        if res.num_gpus:
            fits.append(available.get("GPU", 0.0) / res.num_gpus)
        workers = int(min(fits)) if fits else 1
    return max(1, min(int(workers), todo))


# ----- bounded dispatch ---------------------------------------------------------------------------------


def bounded_map(
    ray,
    submit: Callable[[Any, Any], Any],
    items: list,
    targets: list,
    per_target: int,
    may_submit: Callable[[Any], bool] | None = None,
) -> Iterator[tuple[Any, Any, Exception | None]]:
    """Run ``submit(target, item)`` for every item with at most `per_target` calls in flight per target.

    Yields ``(item, result, None)`` or ``(item, None, error)`` in completion order. This
    window is the engine's backpressure: results are consumed (and committed) as they
    arrive, so the driver never holds more than ``len(targets) * per_target`` of them.
    `may_submit(item)` may hold back the next item (e.g. while results wait to be
    committed in order); with nothing in flight the next item always goes. Calls still
    running when the consumer stops are cancelled.
    """
    load = [0] * len(targets)
    running: dict[Any, tuple[Any, int]] = {}
    queue = deque(items)
    try:
        while queue or running:
            while queue:
                t = min(range(len(targets)), key=load.__getitem__)
                if load[t] >= per_target or (running and may_submit is not None and not may_submit(queue[0])):
                    break
                item = queue.popleft()
                running[submit(targets[t], item)] = (item, t)
                load[t] += 1
            ready, _ = ray.wait(list(running), num_returns=1)
            for ref in ready:
                item, t = running.pop(ref)
                load[t] -= 1
                try:
                    yield item, ray.get(ref), None
                except ray.exceptions.RayError as e:
                    yield item, None, e
    finally:
        for ref in running:
            try:
                ray.cancel(ref)
            except Exception:  # already finished, or an actor call that cannot be cancelled
                pass


def ray_error_message(err: Exception) -> str:
    """One line for a Ray failure (a worker that died more often than retried, a crashed actor)."""
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[-1] if text else ''}"[:300]


# ----- the workers ----------------------------------------------------------------------------------------


def _status_mb(key: str) -> float:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def task_memory_start() -> float:
    """Reset this process's peak-RSS mark (Linux) and return its RSS in MB: a task's memory starts here."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass
    return _status_mb("VmRSS")


def task_memory_peak() -> float:
    """Peak RSS in MB since :func:`task_memory_start` (Linux; 0 elsewhere)."""
    return _status_mb("VmHWM")


def annotate_episode_task(
    uri: str, commit: int, episode: int, plugin: str, params: dict, table_uri: str, schema: pa.Schema
) -> tuple[Any, dict]:
    """Ray task: the local engine's worker for one episode, plus which process ran it."""
    from datasets4d.engine import annotate

    start = task_memory_start()
    out = annotate._work(uri, commit, episode, plugin, params, table_uri, schema)
    return out, {"pid": os.getpid(), "models": len(annotate._INSTANCES), "rss_growth_mb": task_memory_peak() - start}


class AnnotatorActor:
    """Ray actor for learned annotators: the process keeps its loaded model between episodes."""

    def run(self, *args: Any) -> tuple[Any, dict]:
        return annotate_episode_task(*args)


# ----- a stage on Ray ---------------------------------------------------------------------------------------


@dataclass
class RayStageReport(StageReport):
    """What one stage did on Ray: the local engine's report plus which workers did it."""

    workers: dict[int, list[int]] = field(default_factory=dict)  # pid -> episodes it annotated
    models: dict[int, int] = field(default_factory=dict)  # pid -> annotator instances (models) it holds
    resources: dict[str, Any] = field(default_factory=dict)
    task_rss_growth_mb: float = 0.0  # the largest memory growth of one task (its peak RSS over its start)

    def to_dict(self) -> dict[str, Any]:
        return {
            **super().to_dict(),
            "engine": "ray",
            "resources": self.resources,
            "workers": {str(k): v for k, v in self.workers.items()},
            "models": {str(k): v for k, v in self.models.items()},
            "task_rss_growth_mb": round(self.task_rss_growth_mb, 1),
        }


def annotate_ray(
    uri: str,
    names: list[str],
    params: dict[str, Any] | None = None,
    *,
    address: str | None = None,
    workers: int | None = None,
    progress: bool = True,
    commit_every: int = 8,
    commit_seconds: float = 60.0,
    episodes: list[int] | None = None,
    resources: dict[str, dict[str, Any]] | None = None,
    max_retries: int = DEFAULT_MAX_RETRIES,
) -> list[Any]:
    """:func:`datasets4d.annotate.annotate` on a Ray cluster: same plan, same rows, same commits.

    address: a running cluster (``ray start --head`` prints it; ``auto`` finds a local one);
    None starts a local cluster for the run unless this process is already connected.
    workers: tasks (or actors) at once per stage, default as many as the cluster fits.
    resources: per-plugin overrides, e.g. ``{"depth.mono": {"num_gpus": 0.5}}``.
    """
    from datasets4d.engine.annotate import plan

    with cluster(address) as ray:
        ds = Dataset.open(uri)
        stages = plan(ds, list(names), params)
        reports: list[Any] = []
        for stage in stages:
            if stage.skip_reason:
                log.warning(stage.skip_reason)
                reports.append(StageReport(stage.plugin, "", message=stage.skip_reason))
                continue
            reports.append(
                run_stage_ray(
                    ray,
                    ds.uri,
                    stage,
                    workers=workers,
                    progress=progress,
                    commit_every=commit_every,
                    commit_seconds=commit_seconds,
                    only=episodes,
                    overrides=(resources or {}).get(stage.plugin),
                    max_retries=max_retries,
                )
            )
        return reports


def run_stage_ray(
    ray,
    uri: str,
    stage: Any,
    *,
    workers: int | None = None,
    progress: bool = True,
    commit_every: int = 8,
    commit_seconds: float = 60.0,
    only: list[int] | None = None,
    overrides: dict[str, Any] | None = None,
    max_retries: int = DEFAULT_MAX_RETRIES,
) -> RayStageReport:
    """Annotate every episode not yet covered by `stage.name` on Ray, committing in batches on the driver."""
    from tqdm import tqdm

    from datasets4d.engine.annotate import CommitBatcher, EpisodeOutput, _entry, episodes_to_do

    rep = RayStageReport(stage.plugin, stage.name)
    t0 = time.perf_counter()
    with storage.lock(uri, f"annotate.{stage.name}", f"annotate {stage.name} (ray)", wait_s=0.0):
        ds = Dataset.open(uri)
        todo = episodes_to_do(ds, stage.name, only, rep)
        if not todo:
            return rep
        available = cluster_resources(ray)
        res = stage_resources(stage.annotator, overrides, available)
        size = pool_size(res, available, workers, len(todo))
        rep.resources = {**res.ray_options(), "actor": res.actor, "workers": size}
        stage.provenance["engine"] = "ray"  # recorded when this run creates the annotation
        entry = _entry(stage, ds.annotations().get(stage.name))
        schema = annotation_table_schema(entry)
        args = (uri, ds.version)
        static = (stage.plugin, stage.resolved_params(), ds.table_uri(stage.name), schema)

        if res.actor:
            actor_cls = ray.remote(AnnotatorActor).options(
                **res.ray_options(), max_restarts=max_retries, max_task_retries=max_retries
            )
            targets, per_target = [actor_cls.remote() for _ in range(size)], CALLS_PER_ACTOR
            submit = lambda actor, e: actor.run.remote(*args, e, *static)  # noqa: E731
        else:
            task = ray.remote(annotate_episode_task).options(**res.ray_options(), max_retries=max_retries)
            targets, per_target = [None] * size, 1
            submit = lambda _, e: task.remote(*args, e, *static)  # noqa: E731

        batch = CommitBatcher(uri, stage, entry, schema, rep, commit_every, commit_seconds)
        bar = tqdm(
            total=len(todo),
            desc=f"{stage.name} (ray x{size})",
            unit="ep",
            disable=None if progress else True,
            dynamic_ncols=True,
        )
        try:
            for episode, result, err in bounded_map(ray, submit, todo, targets, per_target):
                if err is not None:
                    out = EpisodeOutput(
                        episode=episode,
                        status="failed",
                        message=f"episode {episode}: Ray worker failed after {max_retries} retries: {ray_error_message(err)}",
                    )
                else:
                    out, who = result
                    rep.workers.setdefault(who["pid"], []).append(episode)
                    rep.models[who["pid"]] = who["models"]
                    rep.task_rss_growth_mb = max(rep.task_rss_growth_mb, who["rss_growth_mb"])
                batch.add(out, bar=bar)
            batch.flush()
        finally:
            bar.close()
            if res.actor:
                for actor in targets:
                    ray.kill(actor)  # frees its GPU for the next stage
    rep.seconds = time.perf_counter() - t0
    return rep
