"""Scene flow, camera pose and dynamic masks against exact synthetic ground truth and real RGB-D data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import datasets4d as d4d
from annotators.masks import mask_iou
from annotators.pose import relative_pose_error
from annotators.sceneflow import epe3d
from datasets4d.engine.local import annotate

GT_URI = "synthetic://tabletop?episodes=2&frames=6&seed=31&size=96x64&gt=flow,sceneflow,mask"


@pytest.fixture(scope="module")
def gt_ds(tmp_path_factory) -> str:
    path = str(tmp_path_factory.mktemp("geo") / "ds")
    d4d.ingest([GT_URI], path, progress=False)
    return path


def test_exact_depth_and_flow_give_exact_scene_flow(gt_ds):
    rep = annotate(gt_ds, ["sceneflow"], {"flow": "flow.gt", "depth": "frames"}, progress=False)[0]
    assert rep.name == "sceneflow@depth=frames-flow=flow.gt" and len(rep.done) == 2
    ds = d4d.open_dataset(gt_ds)
    entry = ds.annotations()[rep.name]
    assert entry["provenance"]["inputs"] == {"depth": "frames", "flow": "flow.gt", "pose": "frames"}
    for e in ds.episode_ids():
        win = ds.read_window(
            e,
            "cam0",
            0,
            6,
            [f"{rep.name}/sceneflow", f"{rep.name}/object_motion", "sceneflow.gt/sceneflow", "mask.gt/dynamic"],
        )
        m = epe3d(win[f"{rep.name}/sceneflow"], win["sceneflow.gt/sceneflow"])
        epe_mm = m["epe3d_m"] * 1000
        print(
            f"episode {e}: exact inputs EPE3D {epe_mm:.3f} mm, Acc3DS {m['acc3ds']:.3f}, coverage {m['coverage']:.3f}"
        )
        assert m["epe3d_m"] < 0.001 and m["acc3ds"] == 1.0 and m["coverage"] > 0.95  # depth16 / flow16 rounding only
        assert np.isnan(win[f"{rep.name}/sceneflow"][-1]).all()
        motion = np.linalg.norm(win[f"{rep.name}/object_motion"][:-1], axis=-1)
        static = ~win["mask.gt/dynamic"][:-1].astype(bool) & np.isfinite(motion)
        assert np.median(motion[static]) < 0.001  # ego-motion removed: static surfaces do not move


def test_estimated_flow_scene_flow_and_dynamic_masks(gt_ds):
    reps = annotate(gt_ds, ["mask.dynamic", "sceneflow", "flow.dis"], progress=False)  # run in dependency order
    assert [r.plugin for r in reps] == ["flow.dis", "sceneflow", "mask.dynamic"]
    sf_name, mask_name = reps[1].name, reps[2].name
    ds = d4d.open_dataset(gt_ds)
    assert ds.annotations()[sf_name]["provenance"]["inputs"]["flow"] == "flow.dis@medium"
    ious = []
    for e in ds.episode_ids():
        win = ds.read_window(
            e,
            "cam0",
            0,
            6,
            [
                f"{sf_name}/sceneflow",
                "sceneflow.gt/sceneflow",
                f"{mask_name}/dynamic",
                f"{mask_name}/valid",
                "mask.gt/dynamic",
            ],
        )
        m = epe3d(win[f"{sf_name}/sceneflow"], win["sceneflow.gt/sceneflow"])
        print(f"episode {e}: DIS flow + sensor depth EPE3D {m['epe3d_m'] * 1000:.2f} mm, Acc3DS {m['acc3ds']:.3f}")
        assert m["epe3d_m"] < 0.02 and m["acc3ds"] > 0.9
        ious += [
            mask_iou(win[f"{mask_name}/dynamic"][i], win["mask.gt/dynamic"][i], win[f"{mask_name}/valid"][i])
            for i in range(5)
        ]
    print(f"mask.dynamic IoU vs mask.gt (DIS flow at 96x64): mean {np.mean(ious):.3f}")
    assert np.mean(ious) > 0.2
    # from exact scene flow the masks are close to the exact ones
    exact = annotate(gt_ds, ["mask.dynamic"], {"sceneflow": "sceneflow@depth=frames-flow=flow.gt"}, progress=False)[0]
    ds = d4d.open_dataset(gt_ds)
    ious = []
    for e in ds.episode_ids():
        win = ds.read_window(e, "cam0", 0, 6, [f"{exact.name}/dynamic", f"{exact.name}/valid", "mask.gt/dynamic"])
        ious += [
            mask_iou(win[f"{exact.name}/dynamic"][i], win["mask.gt/dynamic"][i], win[f"{exact.name}/valid"][i])
            for i in range(5)
        ]
    print(f"mask.dynamic IoU vs mask.gt (exact scene flow): mean {np.mean(ious):.3f}")
    assert np.mean(ious) > 0.5
    assert d4d.verify(gt_ds, full=True).ok


def test_kissicp_on_synthetic_scenes(tmp_path):
    path = str(tmp_path / "ds")
    d4d.ingest(["synthetic://tabletop?episodes=1&frames=6&seed=3&size=320x240"], path, progress=False)
    annotate(path, ["pose.kissicp"], progress=False)
    ds = d4d.open_dataset(path)
    win = ds.read_window(0, "cam0", 0, 6, ["pose", "pose.kissicp/pose", "pose.kissicp/ok", "pose.kissicp/points"])
    m = relative_pose_error(win["pose.kissicp/pose"], win["pose"])
    rpe = f"{m['rpe_trans_cm']:.2f} cm / {m['rpe_rot_deg']:.3f} deg"
    print(f"pose.kissicp synthetic RPE {rpe} (GT step {m['gt_step_cm']:.2f} cm)")
    assert m["rpe_trans_cm"] < 0.5 and m["rpe_rot_deg"] < 0.3
    assert win["pose.kissicp/ok"].all() and (win["pose.kissicp/points"] > 200).all()
    assert np.allclose(win["pose.kissicp/pose"][0], np.eye(4))  # world = the first camera
    assert ds.annotations()["pose.kissicp"]["provenance"]["model_id"].startswith("kiss-icp")


def ingest_slambook(root: Path, path: str) -> np.ndarray:
    """Ingest slambook2's 5 RGB-D frames (the images source reads color/, depth/ in mm, pose.txt): GT c2w poses."""
    d4d.ingest([str(root)], path, intrinsics="518,519,325.5,253.5", progress=False)
    return d4d.open_dataset(path).read_window(0, "cam0", 0, 5, ["pose"])["pose"]


def test_kissicp_on_real_rgbd_frames(shared_data, tmp_path):
    path = str(tmp_path / "ds")
    gt = ingest_slambook(shared_data / "rgbd" / "slambook2_rgbd_5frames", path)
    annotate(path, ["pose.kissicp"], progress=False)
    est = d4d.open_dataset(path).read_window(0, "cam0", 0, 5, ["pose.kissicp/pose"])["pose.kissicp/pose"]
    m = relative_pose_error(est, gt)
    rpe = f"{m['rpe_trans_cm']:.2f} cm / {m['rpe_rot_deg']:.2f} deg"
    print(f"pose.kissicp slambook2 RPE {rpe} (GT step {m['gt_step_cm']:.1f} cm)")
    assert (
        m["rpe_trans_cm"] < 8.0 and m["rpe_rot_deg"] < 1.5
    )  # steps of ~50 cm and 15 deg: the visual first guess matters
