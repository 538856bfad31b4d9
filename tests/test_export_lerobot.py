"""LeRobot v3 export, loaded back by the real lerobot library with identical values."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import exported_with_cli, run_d4d

from datasets4d import open_dataset

URI = "synthetic://tabletop?episodes=3&frames=12&seed=7&size=96x64&gt=flow"


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from datasets4d.engine.ingest import ingest

    root = tmp_path_factory.mktemp("lerobot")
    ds = str(root / "ds")
    ingest([URI], ds, progress=False)
    return ds, exported_with_cli(ds, "lerobot", root / "lr")


def test_lerobot_loads_identical_values(exported, monkeypatch, tmp_path):
    ds_path, out = exported
    monkeypatch.setenv("HF_DATASETS_CACHE", str(tmp_path / "hf-cache"))
    from datasets4d.util.compat import import_lerobot_dataset

    LeRobotDataset = import_lerobot_dataset()
    lr = LeRobotDataset("datasets4d/export-test", root=out)
    ds = open_dataset(ds_path)
    assert len(lr) == ds.num_frames == 36 and lr.meta.total_episodes == 3 and lr.fps == 10
    index = 0
    for new_id, e in enumerate(ds.episode_ids()):
        want = ds.read_window(e, "cam0", 0, None, ["rgb", "state", "action"])
        task = ds.episode_info(e)
        for t in range(task.num_frames):
            item = lr[index]
            assert item["episode_index"].item() == new_id and item["frame_index"].item() == t
            np.testing.assert_array_equal(item["observation.state"].numpy(), want["state"][t])
            np.testing.assert_array_equal(item["action"].numpy(), want["action"][t])
            img = (item["observation.images.cam0"].numpy().transpose(1, 2, 0) * 255).round()
            mse = np.mean((img - want["rgb"][t].astype(np.float64)) ** 2)
            assert 10 * np.log10(255**2 / mse) > 33, (e, t, mse)  # H.264 crf 18 of already-decoded frames
            assert item["task"] == next(r["task"] for r in ds.episodes() if r["episode"] == e)
            index += 1
    stats = lr.meta.stats
    np.testing.assert_allclose(
        stats["observation.state"]["mean"],
        np.concatenate([ds.read_window(e, "cam0", 0, None, ["state"])["state"] for e in ds.episode_ids()]).mean(0),
        rtol=1e-6,
    )
    assert stats["observation.images.cam0"]["mean"].shape == (3, 1, 1)


def test_layout_and_refusals(exported, tmp_path):
    ds_path, out = exported
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_frames"] == 36
    assert info["features"]["observation.images.cam0"]["shape"] == [64, 96, 3]
    assert (out / "videos/observation.images.cam0/chunk-000/file-002.mp4").exists()
    r = run_d4d("export", ds_path, "--format", "lerobot", "--out", str(out))
    assert r.returncode == 1 and "not empty" in r.stderr and "--overwrite" in r.stderr
    r = run_d4d("export", ds_path, "--format", "lerobot", "--out", str(out), "--overwrite", "--episodes", "1")
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "meta/info.json").read_text())["total_episodes"] == 1
    r = run_d4d("export", ds_path, "--format", "lerobot", "--out", ds_path, "--overwrite")
    assert r.returncode == 1 and "refusing" in r.stderr
    assert open_dataset(ds_path).num_frames == 36
