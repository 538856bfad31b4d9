"""WebDataset export: tar shards read back with `tarfile`, compared with the dataset's values."""

from __future__ import annotations

import json
import tarfile
from collections import defaultdict

import cv2
import numpy as np
import pytest
from conftest import exported_with_cli, run_d4d

from datasets4d import open_dataset
from datasets4d.codecs import from_spec


@pytest.fixture(scope="module")
def exported(small_ds, tmp_path_factory):
    return small_ds, exported_with_cli(
        small_ds, "webdataset", tmp_path_factory.mktemp("wds") / "shards", "--shard-size", "25"
    )


def _samples(out):
    samples: dict[str, dict[str, bytes]] = defaultdict(dict)
    order = []
    for shard in sorted(out.glob("shard-*.tar")):
        with tarfile.open(shard) as tar:
            for m in tar.getmembers():
                key, ext = m.name.split(".", 1)
                if key not in samples:
                    order.append(key)
                elif order[-1] != key:
                    raise AssertionError(f"{m.name}: files of a sample are not consecutive")
                samples[key][ext] = tar.extractfile(m).read()
    return order, samples


def test_shards_hold_every_frame_with_its_values(exported):
    ds_path, out = exported
    ds = open_dataset(ds_path)
    index = json.loads((out / "shards.json").read_text())
    assert index["samples"] == 60 and [s["samples"] for s in index["shards"]] == [25, 25, 10]
    order, samples = _samples(out)
    assert len(order) == 60 and order[0] == "e000000-cam0-f000000"
    flow16 = from_spec({"codec": "flow16"})
    for e in ds.episode_ids():
        want = ds.read_window(
            e, "cam0", 0, None, ["rgb", "depth", "state", "action", "pose", "intrinsics", "flow.gt/flow"]
        )
        for t in (0, 7, 19):
            s = samples[f"e{e:06d}-cam0-f{t:06d}"]
            assert set(s) == {"rgb.jpg", "depth.png", "flow.png", "json"}
            rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(s["rgb.jpg"], np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            assert np.abs(rgb.astype(int) - want["rgb"][t]).mean() < 3  # JPEG q95
            depth_mm = cv2.imdecode(np.frombuffer(s["depth.png"], np.uint8), cv2.IMREAD_UNCHANGED)
            assert depth_mm.dtype == np.uint16
            np.testing.assert_allclose(depth_mm / 1000.0, want["depth"][t], atol=0.0006)
            np.testing.assert_allclose(
                flow16.decode(s["flow.png"]), want["flow.gt/flow"][t], atol=1 / 64, equal_nan=True
            )
            meta = json.loads(s["json"])
            assert meta["episode"] == e and meta["frame"] == t and meta["camera"] == "cam0"
            np.testing.assert_array_equal(np.float32(meta["state"]), want["state"][t])
            np.testing.assert_array_equal(np.float32(meta["action"]), want["action"][t])
            np.testing.assert_array_equal(np.array(meta["pose"]).reshape(4, 4), want["pose"][t])
            np.testing.assert_array_equal(np.float32(meta["intrinsics"]).reshape(3, 3), want["intrinsics"][t])


def test_refuses_non_empty_out(exported):
    ds_path, out = exported
    r = run_d4d("export", ds_path, "--format", "webdataset", "--out", str(out))
    assert r.returncode == 1 and "not empty" in r.stderr
    r = run_d4d("export", ds_path, "--format", "webdataset", "--out", str(out), "--overwrite", "--flow", "flow.nope")
    assert r.returncode == 1 and "flow.nope" in r.stderr
    assert len(list(out.glob("shard-*.tar"))) == 3  # a refused or failed export leaves OUT as it was
