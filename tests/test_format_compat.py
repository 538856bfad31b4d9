"""A format-1.0 dataset written before the restructure opens, verifies, reads the same arrays and grows.

`tests/data/format-1.0/` was written by commit 06f482f's code: two synthetic episodes (6 frames,
64x48, H.264 RGB, sensor depth, `flow.gt`, `sceneflow.gt`, `mask.gt`) annotated with `flow.dis` and
`caption.meta`. `format-1.0-expected.json` holds that code's shapes, dtypes and sha256 of every
column read back with `read_window` (NaN replaced by -7 before hashing).
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import run_d4d

import datasets4d as d4d

DATA = Path(__file__).resolve().parent / "data"


@pytest.fixture
def old_dataset(tmp_path) -> str:
    """A copy of the format-1.0 dataset (tests must not change the checked-in files)."""
    path = tmp_path / "old"
    shutil.copytree(DATA / "format-1.0", path)
    return str(path)


def test_an_old_dataset_verifies_and_reads_the_same_arrays(old_dataset):
    r = run_d4d("verify", old_dataset, "--full")
    assert r.returncode == 0, r.stdout + r.stderr
    expected = json.loads((DATA / "format-1.0-expected.json").read_text())
    ds = d4d.open_dataset(old_dataset)
    assert ds.version == expected["card_version"]
    columns = sorted({key.split("/", 1)[1] for key in expected["windows"]})
    for e in ds.episode_ids():
        win = ds.read_window(episode=e, camera=ds.cameras()[0], start=0, length=6, columns=columns)
        for c in columns:
            v = win[c]
            digest = hashlib.sha256(np.ascontiguousarray(np.nan_to_num(v, nan=-7.0)).tobytes()).hexdigest()
            assert [list(v.shape), str(v.dtype), digest] == expected["windows"][f"{e}/{c}"], (e, c)


def test_an_old_dataset_takes_new_episodes_and_annotations(old_dataset):
    r = run_d4d("ingest", "synthetic://tabletop?episodes=1&frames=4&seed=9&size=64x48", "--into", old_dataset)
    assert r.returncode == 0, r.stderr
    r = run_d4d("annotate", old_dataset, "--with", "flow.dis,caption.meta", "--no-progress")
    assert r.returncode == 0, r.stderr
    ds = d4d.open_dataset(old_dataset)
    assert ds.episode_ids() == [0, 1, 2]
    assert ds.annotated_episodes("flow.dis@medium") == {0, 1, 2}
    r = run_d4d("verify", old_dataset, "--full")
    assert r.returncode == 0, r.stdout + r.stderr
