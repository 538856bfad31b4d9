"""Ray engine scaling: flow.dis annotation (and ingest) with the local engine and with Ray at 1 and 2 workers.

A synthetic tabletop dataset (default 8 episodes x 32 frames at 320x240, H.264 RGB) is
made once; every timed run annotates a fresh copy of it with ``flow.dis`` (preset medium,
forward-backward check on: the default). Configurations, each timed on the same data:

* local, in-process (``--workers 1``, the default local engine);
* local process pool, 2 workers (the local engine's ``--workers 2``);
* Ray, 1 and 2 workers, on a local 2-CPU cluster started once (its start-up and the
  first, cold run that starts worker processes are reported separately; timed runs are warm).

The ingest table does the same for ``d4d ingest`` of 8 one-episode synthetic inputs
(rendering and H.264 encoding are the work). Each run is repeated ``--repeat`` times, the
best is kept (the machine may be shared); frames/s and the ratio to the local engine are
printed side by side.

OpenCV's DIS already spreads one flow computation over all cores, so on a 2-core machine
the in-process local engine is not a 1-core baseline; ``--cv-threads 1`` pins OpenCV to one
thread per process to show the engines' process-level scaling.

Usage: python benchmarks/ray_scale.py [--episodes 8] [--frames 32] [--size 320x240] [--repeat 2] [--no-ingest]
       [--cv-threads 1]
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import tempfile
import time
import warnings
from pathlib import Path
from typing import Callable


def best_of(repeat: int, run: Callable[[], float]) -> float:
    """The least of `repeat` timings of `run` (the least disturbed on a shared machine)."""
    return min(run() for _ in range(repeat))


def timed_annotation(base: str, work: Path, fn: Callable[[str], object]) -> float:
    """Seconds `fn` takes to annotate a fresh copy of the dataset `base` (every report must succeed)."""
    path = str(work / f"copy-{time.monotonic_ns()}")
    shutil.copytree(base, path)
    t0 = time.perf_counter()
    reports = fn(path)
    seconds = time.perf_counter() - t0
    assert all(not r.failed for r in reports), reports
    shutil.rmtree(path, ignore_errors=True)
    return seconds


def timed_ingest(uris: list[str], work: Path, fn: Callable[[list[str], str], object]) -> float:
    """Seconds `fn` takes to ingest `uris` into a fresh dataset (every input must be added)."""
    path = str(work / f"ingest-{time.monotonic_ns()}")
    t0 = time.perf_counter()
    res = fn(uris, path)
    seconds = time.perf_counter() - t0
    assert len(res.added) == len(uris) and not res.failures, res
    shutil.rmtree(path, ignore_errors=True)
    return seconds


def table(title: str, frames: int, rows: list[tuple[str, float]]) -> None:
    """Print one markdown table: seconds, frames/s and speed relative to the first row per engine."""
    base = rows[0][1]
    print(f"\n{title} ({frames} frames)")
    print(f"| {'engine':<28} | {'seconds':>8} | {'frames/s':>9} | {'vs local':>8} |")
    print(f"|{'-' * 30}|{'-' * 10}|{'-' * 11}|{'-' * 10}|")
    for name, s in rows:
        print(f"| {name:<28} | {s:8.2f} | {frames / s:9.1f} | {base / s:7.2f}x |")


def parse_args() -> argparse.Namespace:
    """The command line (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--frames", type=int, default=32)
    p.add_argument("--size", default="320x240")
    p.add_argument("--repeat", type=int, default=2)
    p.add_argument("--no-ingest", action="store_true", help="only the annotation table")
    p.add_argument(
        "--cv-threads",
        type=int,
        help="OpenCV threads per process (default: OpenCV's, all cores); 1 shows "
        "the engines' own process-level scaling",
    )
    return p.parse_args()


# The library, cv2 and Ray are imported inside the functions below: main sets OPENCV_FOR_THREADS_NUM first.


def start_ray(args: argparse.Namespace, env: dict[str, str]) -> None:
    """Start the local 2-CPU Ray cluster (its workers get `env`) and print its start-up time."""
    import ray

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="lance is not fork-safe")
        t0 = time.perf_counter()
        ray.init(
            num_cpus=2,
            include_dashboard=False,
            logging_level=logging.WARNING,
            runtime_env={"env_vars": env} if env else None,
        )
        print(
            f"ray.init(num_cpus=2): {time.perf_counter() - t0:.1f} s; OpenCV threads per process: "
            f"{args.cv_threads or 'default (all cores)'}; "
            f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
        )


def annotation_rows(repeat: int, base: str, work: Path) -> list[tuple[str, float]]:
    """Best seconds of flow.dis annotation of a copy of `base` per engine configuration."""
    from datasets4d.engine.local import annotate
    from datasets4d.engine.ray_annotate import annotate_ray

    def best(fn: Callable, **kw) -> float:
        return best_of(
            repeat, lambda: timed_annotation(base, work, lambda d: fn(d, ["flow.dis"], progress=False, **kw))
        )

    return [
        ("local, in-process", best(annotate)),
        ("local, process pool x2", best(annotate, workers=2)),
        ("ray, 1 worker", best(annotate_ray, workers=1)),
        ("ray, 2 workers", best(annotate_ray, workers=2)),
    ]


def ingest_rows(repeat: int, uris: list[str], work: Path) -> list[tuple[str, float]]:
    """Best seconds of ingesting `uris` per engine configuration."""
    import datasets4d as d4d
    from datasets4d.engine.ray_ingest import ingest_ray

    def best(fn: Callable, **kw) -> float:
        return best_of(repeat, lambda: timed_ingest(uris, work, lambda u, d: fn(u, d, progress=False, **kw)))

    return [
        ("local", best(d4d.ingest)),
        ("ray, 1 worker", best(ingest_ray, workers=1)),
        ("ray, 2 workers", best(ingest_ray, workers=2)),
    ]


def main() -> None:
    """Make the dataset, time every engine configuration and print the tables."""
    args = parse_args()
    env = {"OPENCV_FOR_THREADS_NUM": str(args.cv_threads)} if args.cv_threads else {}
    os.environ.update(env)  # before cv2 is imported here; spawned pool workers and Ray workers get it too
    import ray

    import datasets4d as d4d
    from datasets4d.engine.ray_annotate import annotate_ray

    work = Path(tempfile.mkdtemp(prefix="d4d-ray-scale-"))
    try:
        uris = [
            f"synthetic://tabletop?episodes=1&frames={args.frames}&seed={s}&size={args.size}&gt="
            for s in range(args.episodes)
        ]
        base = str(work / "base")
        t0 = time.perf_counter()
        d4d.ingest(uris, base, progress=False)
        print(
            f"dataset: {args.episodes} episodes x {args.frames} frames at {args.size} "
            f"(made in {time.perf_counter() - t0:.1f} s)"
        )
        n = args.episodes * args.frames
        start_ray(args, env)
        cold = timed_annotation(base, work, lambda d: annotate_ray(d, ["flow.dis"], progress=False, workers=2))
        print(f"first (cold) Ray run, 2 workers, worker processes starting: {cold:.2f} s ({n / cold:.1f} frames/s)")
        table("annotate flow.dis (preset medium, forward-backward check)", n, annotation_rows(args.repeat, base, work))
        if not args.no_ingest:
            table("ingest synthetic tabletop (render + H.264 encode)", n, ingest_rows(args.repeat, uris, work))
        ray.shutdown()
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
