"""`d4d view`: a Rerun .rrd that exists, is non-trivial and reads back with the logged entities."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import run_d4d

from datasets4d import ingest, open_dataset
from datasets4d.analysis.view import derive_sceneflow, write_recording

URI = "synthetic://tabletop?episodes=2&frames=8&seed=6&size=96x64&gt=flow,sceneflow"


@pytest.fixture(scope="module")
def ds_path(tmp_path_factory) -> str:
    path = str(tmp_path_factory.mktemp("view") / "ds")
    ingest([URI], path, progress=False)
    return path


def _chunks(path):
    from rerun.chunk import RrdReader

    return RrdReader(str(path)).stream().to_chunks()


def test_recording_reads_back_with_every_entity(ds_path, tmp_path):
    out = tmp_path / "ep1.rrd"
    r = run_d4d("view", ds_path, "--episode", "1", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert out.stat().st_size > 50_000
    chunks = _chunks(out)
    paths = {c.entity_path for c in chunks}
    want = {
        "/world/cam0",
        "/world/cam0/image",
        "/world/cam0/image/rgb",
        "/world/cam0/image/depth",
        "/flow/cam0",
        "/world/cam0/sceneflow/points",
        "/world/cam0/sceneflow/motion",
        "/world/trajectory/cam0",
        "/action",
        "/state",
        "/task",
    }
    assert want <= paths, want - paths
    rows = {p: sum(c.num_rows for c in chunks if c.entity_path == p) for p in want}
    assert rows["/world/cam0/image/rgb"] == 8 and rows["/action"] == 8
    timelines = {t for c in chunks for t in c.timeline_names}
    assert {"frame", "time"} <= timelines
    batch = next(c for c in chunks if c.entity_path == "/world/cam0/image" and c.num_rows).to_record_batch()
    assert any("Pinhole" in name for name in batch.schema.names)


def test_derived_sceneflow_matches_ground_truth(ds_path, tmp_path):
    """Without a sceneflow annotation the view derives it from depth + flow + K (FORMAT.md)."""
    ds = open_dataset(ds_path)
    w = ds.read_window(0, "cam0", 2, 2, ["depth", "intrinsics", "flow.gt/flow", "sceneflow.gt/sceneflow"])
    got = derive_sceneflow(w["depth"][0], w["depth"][1], w["flow.gt/flow"][0], w["intrinsics"][0])
    gt = w["sceneflow.gt/sceneflow"][0]
    both = np.all(np.isfinite(got), -1) & np.all(np.isfinite(gt), -1)
    assert both.mean() > 0.7
    err = np.linalg.norm(got[both] - gt[both], axis=-1)
    assert np.median(err) < 0.003  # nearest-pixel depth sampling at t+1: millimetres on smooth surfaces
    res = write_recording(ds, 0, str(tmp_path / "ep0.rrd"), progress=False)
    assert "world/cam0/sceneflow/motion" in res["entities"]


def test_bad_input(ds_path, tmp_path):
    r = run_d4d("view", ds_path, "--episode", "7", "--out", str(tmp_path / "x.rrd"))
    assert r.returncode == 1 and "no episode 7" in r.stderr and "Traceback" not in r.stderr
    r = run_d4d("view", ds_path, "--episode", "0", "--out", str(tmp_path / "x.mp4"))
    assert r.returncode == 1 and ".rrd" in r.stderr
