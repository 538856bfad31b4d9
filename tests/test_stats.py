"""`d4d stats` against statistics computed directly from the decoded data (the ground truth)."""

from __future__ import annotations

import json

import lance
import numpy as np
import pytest
from conftest import run_d4d

from datasets4d import create_dataset, ingest, open_dataset
from datasets4d.analysis.lerobot_stats import lerobot_stats
from datasets4d.analysis.merge import QKEYS, QUANTILES
from datasets4d.analysis.stats import compute_stats
from datasets4d.analysis.stats_text import format_stats
from datasets4d.core.summaries_table import summaries_schema
from datasets4d.summaries.annotation import summarize_annotation

URI = "synthetic://tabletop?episodes=3&frames=20&seed=4&size=96x64&gt=flow,sceneflow,mask"


@pytest.fixture(scope="module")
def ds_path(tmp_path_factory) -> str:
    path = str(tmp_path_factory.mktemp("stats") / "ds")
    ingest([URI], path, progress=False)
    return path


def _all(ds, column):
    return np.concatenate([ds.read_window(e, "cam0", 0, None, [column])[column] for e in ds.episode_ids()])


def test_state_action_moments_exact_and_quantiles_within_bound(ds_path):
    ds = open_dataset(ds_path)
    st = compute_stats(ds)
    for key in ("state", "action"):
        data = _all(ds, key).astype(np.float64)
        got = st[key]
        assert got["count"] == len(data) == 60
        np.testing.assert_allclose(got["mean"], data.mean(0), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(got["std"], data.std(0), rtol=1e-6, atol=1e-9)
        np.testing.assert_array_equal(got["min"], data.min(0))
        np.testing.assert_array_equal(got["max"], data.max(0))
        truth = np.quantile(data, QUANTILES, axis=0)
        bound = np.array(got["quantile_error_bound"])
        for q, row in zip(QKEYS, truth):
            assert np.all(np.abs(np.array(got[q]) - row) <= bound + 1e-12), (key, q)


def test_depth_flow_and_motion_against_decoded_frames(ds_path):
    ds = open_dataset(ds_path)
    st = compute_stats(ds)
    depth = _all(ds, "depth")
    valid = depth[depth > 0]
    d = st["depth"]["sensor"]
    assert d["valid_fraction"] == pytest.approx(valid.size / depth.size)
    assert d["min_m"] == pytest.approx(valid.min(), abs=1e-3)  # storage rounds to millimetres
    assert d["max_m"] == pytest.approx(valid.max(), abs=1e-3)
    assert d["mean_m"] == pytest.approx(valid.mean(), abs=1e-3)
    assert d["q50"] == pytest.approx(np.median(valid), abs=d["quantile_error_bound"] + 1e-3)

    flow = _all(ds, "flow.gt/flow")
    mag = np.hypot(flow[..., 0], flow[..., 1])
    mag = mag[np.isfinite(mag)]
    f = st["flow"]["flow.gt"]
    assert f["valid_fraction"] == pytest.approx(mag.size / (flow.shape[0] * flow.shape[1] * flow.shape[2]), abs=1e-3)
    assert f["mean_px"] == pytest.approx(mag.mean(), abs=0.01)  # flow16 stores 1/64 px
    for q, v in zip(QKEYS, np.quantile(mag, QUANTILES)):
        assert f[q] == pytest.approx(v, abs=f["quantile_error_bound"] + 0.02)
    # motion score: 100 * mean |flow| / image diagonal, per episode
    for e in ds.episode_ids():
        fl = ds.read_window(e, "cam0", 0, None, ["flow.gt/flow"])["flow.gt/flow"]
        m = np.hypot(fl[..., 0], fl[..., 1])
        want = 100 * np.nanmean(m) / np.hypot(96, 64)
        assert st["motion"]["scores"][str(e)] == pytest.approx(want, rel=0.01)
    assert st["motion"]["static"] == []
    assert st["sceneflow"]["sceneflow.gt"]["valid_fraction"] == pytest.approx(f["valid_fraction"], abs=1e-3)
    assert 0 < st["masks"]["mask.gt"]["dynamic_fraction"] < 0.5


def test_counts_coverage_and_groups(ds_path):
    ds = open_dataset(ds_path)
    st = compute_stats(ds, by="episode")
    assert (st["episodes"], st["frames"]) == (3, 60)
    assert st["hours"] == pytest.approx(60 / 10 / 3600)
    assert st["sources"] == {"synthetic": {"episodes": 3, "frames": 60, "hours": pytest.approx(60 / 10 / 3600)}}
    assert st["resolutions"] == {"96x64": 60} and st["fps"] == {"10": 3}
    cov = st["coverage"]
    for k in ("depth_sensor", "pose", "state", "action", "flow", "sceneflow", "mask"):
        assert cov[k]["fraction"] == 1.0, k
    assert cov["caption"]["fraction"] == 0.0
    assert set(st["annotations"]) == {"flow.gt", "sceneflow.gt", "mask.gt"}
    assert st["annotations"]["flow.gt"]["plugin"] == "synthetic"
    assert list(st["groups"]) == ["0", "1", "2"] and all(g["frames"] == 20 for g in st["groups"].values())
    assert st["tasks"]["count"] == 3 and st["tasks"]["vocabulary_size"] > 3
    text = format_stats(st)
    assert "3 episodes, 60 frames" in text and "flow.gt" in text and "by episode" in text


def test_summaries_table_is_read(ds_path, tmp_path):
    """The annotate engine's `summaries` table: its rows replace the ingest-time ones."""
    import shutil

    copy = tmp_path / "ds"
    shutil.copytree(ds_path, copy)
    ds = open_dataset(str(copy))
    fl = ds.read_window(0, "cam0", 0, None, ["flow.gt/flow"])["flow.gt/flow"]
    # a distinguishable summary (half the motion), on frames thinned as the annotate engine does
    half = [{"flow": f[::4, ::4] * 0.5} for f in fl]
    summary = summarize_annotation("flow", half)
    tbl = lance.write_dataset(
        __import__("pyarrow").Table.from_pylist(
            [{"episode": 0, "annotation": "flow.gt", "summary": json.dumps(summary)}], schema=summaries_schema()
        ),
        str(copy / "summaries.lance"),
    )
    card = json.loads((copy / "dataset.json").read_text())
    card["tables"]["summaries"] = tbl.version
    (copy / "dataset.json").write_text(json.dumps(card))
    before = compute_stats(open_dataset(ds_path))["motion"]["scores"]
    after = compute_stats(open_dataset(str(copy)))["motion"]["scores"]
    assert after["0"] == pytest.approx(before["0"] / 2, rel=0.05)  # thinning samples 1/16 of the pixels
    assert after["1"] == before["1"]


def test_summarize_annotation_kinds():
    rng = np.random.default_rng(0)
    depth = summarize_annotation(
        "depth", [{"depth": np.where(rng.random((48, 64)) < 0.2, 0, 2.0).astype(np.float32)}] * 3
    )
    assert depth["frames"] == 3 and depth["min_m"] == depth["max_m"] == 2.0 and 0.75 < depth["valid_fraction"] < 0.85
    caps = summarize_annotation(
        "caption", [{"caption": "Pick up the red cube"}] * 4 + [{"caption": b"place it in the box"}]
    )
    assert caps["captions"] == 2 and caps["lengths"] == {"5": 2} and caps["words"]["the"] == 2
    still = summarize_annotation("flow", [{"flow": np.zeros((48, 64, 2), np.float32)}] * 2)
    assert still["motion_score"] == 0.0 and still["still_frames"] == 2
    assert summarize_annotation("unknown.kind", [{}])["frames"] == 1


def test_lerobot_stats_layout(ds_path, shared_data):
    ds = open_dataset(ds_path)
    st = lerobot_stats(ds)
    ref = json.loads((shared_data / "lerobot/so101_v30_novideo/meta/stats.json").read_text())
    for feature in ("observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert set(st[feature]) == set(ref[feature]), feature
    assert (
        np.array(st["observation.images.cam0"]["mean"]).shape
        == np.array(ref["observation.images.top"]["mean"]).shape
        == (3, 1, 1)
    )
    assert st["observation.state"]["count"] == [60] and len(st["observation.state"]["q50"]) == 5
    rgb = (
        np.concatenate([ds.read_window(e, "cam0", 0, None, ["rgb"])["rgb"] for e in ds.episode_ids()]).reshape(-1, 3)
        / 255
    )
    # ingest summarises the RGB it encodes (before the lossy codec): close to the decoded frames' statistics
    np.testing.assert_allclose(np.array(st["observation.images.cam0"]["mean"]).ravel(), rgb.mean(0), atol=0.01)
    assert st["frame_index"]["max"] == [19] and st["index"]["max"] == [59]


def test_empty_dataset_and_cli(ds_path, tmp_path):
    empty = str(tmp_path / "empty")
    create_dataset(empty)
    st = compute_stats(open_dataset(empty))
    assert st["empty"] and st["episodes"] == 0
    assert "empty" in format_stats(st)
    r = run_d4d("stats", ds_path, "--json", "--by", "source", "--lerobot-stats", str(tmp_path / "stats.json"))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["frames"] == 60 and "synthetic" in out["groups"]
    assert json.loads((tmp_path / "stats.json").read_text())["action"]["count"] == [60]
    bad = run_d4d("stats", str(tmp_path / "nope"))
    assert bad.returncode != 0 and bad.stderr.startswith("d4d: error:") and "Traceback" not in bad.stderr


def test_stats_from_the_annotate_engine(tmp_path):
    """Summaries the annotate engine writes (thinned frames, one row per episode) feed stats and query."""
    import importlib.util

    if importlib.util.find_spec("datasets4d.cli.annotate") is None:
        pytest.skip("the annotate engine is not installed")
    ds_path = str(tmp_path / "ds")
    ingest(["synthetic://tabletop?episodes=2&frames=10&seed=3&size=96x64&gt=flow"], ds_path, progress=False)
    r = run_d4d("annotate", ds_path, "--with", "flow.dis,caption.meta")
    assert r.returncode == 0, r.stderr
    st = compute_stats(open_dataset(ds_path))
    gt, dis = st["flow"]["flow.gt"], st["flow"]["flow.dis@medium"]
    # the same motion measured by DIS on the images and by the exact ground truth
    assert dis["motion_score"]["mean"] == pytest.approx(gt["motion_score"]["mean"], rel=0.25)
    caps = st["captions"]["caption.meta"]
    tasks = {e["task"] for e in open_dataset(ds_path).episodes()}
    assert caps["count"] == 2  # caption.meta: one caption (the task) per episode
    assert set(dict(caps["top_words"])) <= {w for t in tasks for w in t.split()}
    assert st["coverage"]["caption"]["fraction"] == 1.0
    from datasets4d.analysis.query import run_query

    _, rows = run_query(
        open_dataset(ds_path),
        "SELECT episode, motion_score FROM summaries WHERE annotation = 'flow.dis@medium' ORDER BY 1",
    )
    for e, score in rows:  # per-annotation score in the view; stats' per-episode score averages gt and dis
        assert score == pytest.approx(st["motion"]["scores"][str(e)], rel=0.3)
