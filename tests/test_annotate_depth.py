"""Depth annotators: sensor pass-through, stereo on the real Middlebury Motorcycle pair, monocular alignment."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import datasets4d as d4d
from annotators.depth.metrics import depth_metrics
from annotators.depth.mono import align_to_metric, robust_fit
from datasets4d.engine.local import annotate
from datasets4d.format.records import EpisodeData, FrameData

MOTORCYCLE = {"f": 994.978, "cx": 311.193, "cy": 254.877, "doffs": 31.086, "baseline_m": 0.193001}


def test_sensor_depth_passes_through_with_holes(tmp_path):
    path = str(tmp_path / "ds")
    d4d.ingest(["synthetic://tabletop?episodes=1&frames=3&seed=2&size=96x64"], path, progress=False)
    rep = annotate(path, ["depth.sensor"], {"max_depth": 2.0}, progress=False)[0]
    assert rep.name == "depth.sensor@max_depth=2.0" and rep.done == [0]
    ds = d4d.open_dataset(path)
    win = ds.read_window(0, "cam0", 0, 3, ["depth", f"{rep.name}/depth"])
    sensor, out = win["depth"], win[f"{rep.name}/depth"]
    keep = sensor <= 2.0
    assert np.abs(out[keep] - sensor[keep]).max() <= 0.0006  # depth16: +-0.5 mm
    assert (out[~keep] == 0).all() and (~keep).any()  # out of range -> hole (0)
    from annotators.depth.sensor import SensorDepth

    d = np.array([[1.0, 1.0, 3.0], [1.0, np.nan, 1.0]], np.float32)
    clean = SensorDepth(scale=0.5, edge_jump=0.5).clean(d)
    assert clean[1, 1] == 0 and clean[0, 2] == 0 and clean[0, 1] == 0 and clean[0, 0] == 0.5


@pytest.fixture(scope="module")
def motorcycle(shared_data, tmp_path_factory):
    """The rectified Motorcycle pair ingested as one 2-camera, 1-frame episode (lossless PNG RGB)."""
    d = shared_data / "stereo" / "middlebury2014_motorcycle"
    left = cv2.cvtColor(cv2.imread(str(d / "motorcycle_left.png")), cv2.COLOR_BGR2RGB)
    right = cv2.cvtColor(cv2.imread(str(d / "motorcycle_right.png")), cv2.COLOR_BGR2RGB)
    disp = np.load(d / "motorcycle_disp.npz")["arr_0"]
    m = MOTORCYCLE
    K = np.array([[m["f"], 0, m["cx"]], [0, m["f"], m["cy"]], [0, 0, 1]])
    gt = np.where(np.isfinite(disp), m["baseline_m"] * m["f"] / (disp + m["doffs"]), np.nan)
    path = str(tmp_path_factory.mktemp("stereo") / "ds")
    ds = d4d.create_dataset(path, columns={"rgb": {"codec": "png"}})
    frame = FrameData(timestamp=0.0, rgb={"left": left, "right": right}, intrinsics={"left": K, "right": K})
    with ds.writer() as w:
        w.add(
            EpisodeData(
                name="motorcycle",
                cameras=["left", "right"],
                frames=[frame],
                fps=1.0,
                source="test",
                source_uri=str(d),
                embodiment="robot",
                meta={
                    "stereo": {"left": "left", "right": "right", "baseline_m": m["baseline_m"], "doffs_px": m["doffs"]}
                },
            )
        )
    return path, gt


def test_stereo_depth_on_middlebury_motorcycle(motorcycle):
    path, gt = motorcycle
    rep = annotate(path, ["depth.stereo"], progress=False)[0]
    assert rep.name == "depth.stereo" and rep.done == [0], rep
    ds = d4d.open_dataset(path)
    assert set(ds.annotation_index("depth.stereo")) == {(0, "left")}  # depth of the left camera only
    depth = ds.read_window(0, "left", 0, 1, ["depth.stereo/depth"])["depth.stereo/depth"][0]
    m = depth_metrics(depth, gt)
    print(f"depth.stereo Motorcycle: AbsRel {m['absrel']:.4f}, delta1 {m['delta1']:.4f}, coverage {m['coverage']:.3f}")
    assert m["absrel"] <= 0.03 and m["delta1"] >= 0.96 and m["coverage"] > 0.6


def test_stereo_without_a_pair_skips(tmp_path):
    path = str(tmp_path / "mono")
    d4d.ingest(["synthetic://tabletop?episodes=1&frames=2&seed=2&size=64x48"], path, progress=False)
    rep = annotate(path, ["depth.stereo"], progress=False)[0]
    assert "no episode has two cameras" in rep.message and not rep.done


def test_robust_alignment_recovers_metric_depth():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.4, 3.0, (60, 80))
    disparity_like = 2.5 / depth + 0.3  # what a relative model predicts: affine in inverse depth
    ref = depth.copy()
    ref[rng.random(ref.shape) < 0.1] *= 3.0  # outliers in the sparse reference
    out, fit = align_to_metric(disparity_like, ref, metric_model=False, stride=2)
    assert np.allclose(out, depth, rtol=1e-4) and fit["points"] > 100
    out, fit = align_to_metric(depth / 1.7, ref, metric_model=True, stride=2)  # metric model: scale only
    assert np.allclose(out, depth, rtol=1e-4) and abs(fit["scale"] - 1.7) < 1e-3
    s, b = robust_fit(np.arange(10.0), 2 * np.arange(10.0) + 1)
    assert abs(s - 2) < 1e-9 and abs(b - 1) < 1e-9


def test_mono_depth_tiny_random_model_through_the_engine(tmp_path):
    pytest.importorskip("transformers")
    from annotators.models.random_init import depth_anything

    weights = depth_anything(tmp_path / "tiny-da")  # the real architecture, tiny and randomly initialised
    path = str(tmp_path / "ds")
    d4d.ingest(["synthetic://tabletop?episodes=1&frames=3&seed=4&size=96x64"], path, progress=False)
    rep = annotate(path, ["depth.mono"], {"weights": weights, "input_size": 70}, progress=False)[0]
    assert rep.name == "depth.mono@tiny-da-input_size=70" and rep.done == [0], rep
    ds = d4d.open_dataset(path)
    prov = ds.annotations()[rep.name]["provenance"]
    assert prov["inputs"] == {"reference": "frames"} and prov["depth_type"] == "relative"
    assert prov["model_id"] == "DepthAnythingForDepthEstimation (relative)" and len(prov["weights_sha256"]) == 64
    win = ds.read_window(0, "cam0", 0, 3, ["depth", f"{rep.name}/depth"])
    pred, sensor = win[f"{rep.name}/depth"], win["depth"]
    assert pred.shape == sensor.shape and (pred >= 0).all()
    # aligned to the sensor's metric scale: the median depth matches even though the weights are random
    ok = pred > 0
    assert ok.mean() > 0.3 and 0.5 < np.median(pred[ok]) / np.median(sensor[ok]) < 2.0
    # without any metric reference a relative model cannot give metres: the episode is skipped, saying why
    rep = annotate(path, ["depth.mono"], {"weights": weights, "input_size": 70, "reference": "none"}, progress=False)[0]
    assert rep.skipped and "no metric reference depth" in rep.skipped[0]
