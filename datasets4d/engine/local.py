"""The local annotate engine: run a planned stage's episodes in this process or a pool of processes.

Each episode runs :func:`~datasets4d.engine.worker.annotate_to_fragments`; the results are
committed in batches by :class:`~datasets4d.engine.batching.CommitBatcher`, exactly as on Ray.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from functools import partial
from typing import Any, Callable

from tqdm import tqdm

from datasets4d.engine.batching import StageJob, StageReport, open_stage, run_stages
from datasets4d.engine.plan import Stage
from datasets4d.engine.worker import EpisodeOutput, annotate_to_fragments, forget_models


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

    def run(ds_uri: str, stage: Stage) -> StageReport:
        return run_stage(ds_uri, stage, workers, progress, commit_every, commit_seconds, episodes)

    return run_stages(uri, names, params, run)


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
    rep = StageReport(stage.plugin, stage.name)
    t0 = time.perf_counter()
    with open_stage(uri, stage, rep, only, commit_every, commit_seconds) as job:
        if job is None:
            return rep
        bar = tqdm(
            total=len(job.todo), desc=stage.name, unit="ep", disable=None if progress else True, dynamic_ncols=True
        )
        collect = partial(job.batcher.add, bar=bar)
        try:
            if workers <= 1:
                for e in job.todo:
                    collect(annotate_to_fragments(*job.worker_args(e)))
            else:
                _run_pool(job, workers, collect)
            job.batcher.flush()
        finally:
            bar.close()
            forget_models()  # models of this stage are not needed by the next one
    rep.seconds = time.perf_counter() - t0
    return rep


def _run_pool(job: StageJob, workers: int, collect: Callable[[EpisodeOutput], None]) -> None:
    """Run the job's episodes on `workers` spawned processes, a few episodes in flight (bounded)."""
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        queue = list(job.todo)
        running = set()
        while queue or running:
            while queue and len(running) < 2 * workers:
                running.add(pool.submit(annotate_to_fragments, *job.worker_args(queue.pop(0))))
            finished, running = wait(running, return_when=FIRST_COMPLETED)
            for f in finished:
                collect(f.result())
