"""RynnWorld-4D export: 640x480 crop, 8-bit depth over [0, 5] m, colour-coded flow, captions JSON."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import exported_with_cli

from datasets4d import ingest, open_dataset
from datasets4d.export.rynnworld4d import apply_crop, crop_intrinsics, crop_transform
from datasets4d.testing.mp4 import read_mp4, read_mp4_luma
from datasets4d.util.colorize import depth_to_u8, flow_to_rgb

URI = "synthetic://tabletop?episodes=2&frames=6&seed=8&size=96x64&gt=flow"


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("rynn")
    ds = str(root / "ds")
    ingest([URI], ds, progress=False)
    return ds, exported_with_cli(ds, "rynnworld4d", root / "rw")


def test_videos_depth_flow_and_captions(exported):
    ds_path, out = exported
    ds = open_dataset(ds_path)
    caps = json.loads((out / "captions.json").read_text())
    meta = json.loads((out / "metadata.json").read_text())
    assert [c["clip"] for c in caps] == ["e000000-cam0", "e000001-cam0"]
    assert meta["depth"]["range_m"] == [0.0, 5.0] and meta["resolution"] == [640, 480]
    for c, clip in zip(caps, meta["clips"]):
        e = c["episode"]
        want = ds.read_window(e, "cam0", 0, None, ["rgb", "depth", "flow.gt/flow"])
        assert c["caption"] == c["task"] == next(r["task"] for r in ds.episodes() if r["episode"] == e)
        t = clip["crop"]
        rgb = read_mp4(out / c["video"])
        assert rgb.shape == (6, 480, 640, 3)
        assert np.abs(rgb[3].astype(int) - apply_crop(want["rgb"][3], t)).mean() < 4
        depth = read_mp4_luma(out / c["depth"])
        assert depth.shape == (6, 480, 640)
        expected = depth_to_u8(apply_crop(want["depth"][3], t, nearest=True))
        err = np.abs(depth[3].astype(int) - expected)
        assert err.mean() < 0.5 and np.percentile(err, 99) <= 3  # 5 m / 255 = 2 cm per level
        flow = read_mp4(out / c["flow"])
        assert flow.shape == (6, 480, 640, 3) and flow[0].std() > 5
        # the last frame of an episode has no valid flow: black
        assert flow[-1].mean() < 10


def test_crop_transform_and_intrinsics():
    t = crop_transform(96, 64)  # scale 7.5 -> 720x480, crop x from 40
    assert t["resized"] == [720, 480] and t["offset"] == [40, 0]
    k = np.array([[80.0, 0, 47.5], [0, 80.0, 31.5], [0, 0, 1]])
    k2 = crop_intrinsics(k, t)
    point = np.array([0.1, -0.05, 1.0])
    u, v = (k @ point)[:2] / point[2]
    u2, v2 = (k2 @ point)[:2] / point[2]
    # the same scene point lands where resize-then-crop moves its pixel
    assert u2 == pytest.approx((u + 0.5) * 7.5 - 0.5 - 40) and v2 == pytest.approx((v + 0.5) * 7.5 - 0.5)
    t2 = crop_transform(1280, 720)  # 16:9 -> scale 0.6667 -> 853x480, crop x from 106
    assert t2["resized"] == [853, 480] and t2["offset"] == [106, 0]


def test_flow_colour_coding():
    flow = np.zeros((4, 4, 2), np.float32)
    flow[0, 0] = [1, 0]
    flow[0, 1] = [-1, 0]
    flow[1, 1] = np.nan
    img = flow_to_rgb(flow, max_magnitude=1.0)
    assert tuple(img[2, 2]) == (255, 255, 255)  # no motion: white
    assert tuple(img[1, 1]) == (0, 0, 0)  # invalid: black
    assert tuple(img[0, 0]) != tuple(img[0, 1])  # opposite directions, different hues
