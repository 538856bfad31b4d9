"""Shared fixtures: paths to ../shared/data and small synthetic datasets written for real."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import pytest

from datasets4d.engine.ray_cluster import LOCAL_CLUSTER_ENV

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"
SMALL_URI = "synthetic://tabletop?episodes=3&frames=20&seed=1&size=96x64&gt=flow"
# Every Ray cluster the tests start (the fixture's, and those of d4d subprocesses) is set up as d4d sets up
# a local cluster (listening on 127.0.0.1 only, no idle-worker retiring; see LOCAL_CLUSTER_ENV). Ray reads
# these at import and the raylet and subprocesses inherit them, so they are set before anything imports Ray.
for _k, _v in LOCAL_CLUSTER_ENV.items():
    os.environ.setdefault(_k, _v)


def run_d4d(*args: str, timeout: float = 300, **kw) -> subprocess.CompletedProcess:
    """Run the real `d4d` CLI in a subprocess, capturing its output."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run(
        [sys.executable, "-m", "datasets4d.cli", *args], capture_output=True, text=True, timeout=timeout, env=env, **kw
    )


def one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> str:
    """Assert a CLI run failed with exactly one `d4d: error:` line (holding every needle) and no traceback."""
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.startswith("d4d: error:")]
    assert len(lines) == 1, proc.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def exported_with_cli(ds: str, fmt: str, out: Path, *extra: str) -> Path:
    """Export the dataset `ds` to `out` with the real `d4d export` CLI (the test fails on a non-zero exit)."""
    r = run_d4d("export", ds, "--format", fmt, "--out", str(out), *extra)
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture
def torch_one_thread():
    """Tiny models run fastest (and least disturbed by other jobs) on one torch thread; restored after."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.exists():
        pytest.skip(f"{SHARED_DATA} not present")
    return SHARED_DATA


@pytest.fixture(scope="module")
def small_ds(tmp_path_factory) -> str:
    """A 3-episode synthetic dataset (H.264 RGB, exact depth and flow), written once per module."""
    from datasets4d.engine.ingest import ingest

    path = str(tmp_path_factory.mktemp("ds") / "small")
    ingest([SMALL_URI], path, progress=False)
    return path


TRAIN_URI = "synthetic://tabletop?episodes=6&frames=24&seed=0&size=64x48&gt=flow"
HELD_OUT_URI = "synthetic://tabletop?episodes=2&frames=24&seed=7&size=64x48&gt=flow"
NO_FLOW_URI = "synthetic://tabletop?episodes=2&frames=8&seed=3&size=32x24&gt=mask"


def ingested(tmp_path_factory, name: str, uri: str) -> str:
    """A dataset written once per test session (shared by the trainer test modules)."""
    from datasets4d.engine.ingest import ingest

    path = tmp_path_factory.getbasetemp() / f"trainers-{name}"
    if not (path / "dataset.json").exists():
        ingest([uri], str(path), progress=False)
    return str(path)


@pytest.fixture(scope="module")
def train_ds(tmp_path_factory) -> str:
    return ingested(tmp_path_factory, "train", TRAIN_URI)


@pytest.fixture(scope="module")
def held_out_ds(tmp_path_factory) -> str:
    return ingested(tmp_path_factory, "heldout", HELD_OUT_URI)


@contextmanager
def local_ray_cluster() -> Iterator:
    """Start a real local 2-CPU Ray cluster in this process; shut it down (raylet, workers and all) after."""
    ray = pytest.importorskip("ray")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="lance is not fork-safe")
        ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING)
    assert ray.get_runtime_context().gcs_address.startswith("127.0.0.1:"), (
        "the test cluster must listen on loopback only"
    )
    try:
        yield ray
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def ray_cluster():
    """A local Ray cluster shared by a test module (start-up costs seconds)."""
    with local_ray_cluster() as ray:
        yield ray


@pytest.fixture
def fresh_ray_cluster():
    """A local Ray cluster for one test.

    Fault tests kill drivers and workers, and what is left of them must not reach the next test.
    """
    with local_ray_cluster() as ray:
        yield ray
