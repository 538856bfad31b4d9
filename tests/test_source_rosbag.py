"""rosbag source: bags of rendered tabletop frames ingest to the renderer's ground truth.

The bags are written by the real rosbags writer (ROS 1, ROS 2 sqlite3 and mcap storage). The real
evo bags (no images) are read for their poses and tf; bad inputs are corrupted copies.
"""

from __future__ import annotations

import json
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest

import datasets4d as d4d
from datasets4d.errors import D4DError, SourceError
from datasets4d.sources.ros.bag import RosbagLog
from datasets4d.sources.ros.images import decode_compressed_depth, decode_raw_image
from datasets4d.sources.ros.records import TransformRecord
from datasets4d.sources.ros.sync import synchronise
from datasets4d.sources.ros.tf import TfTree
from datasets4d.sources.ros.trajectory import read_tf, read_trajectory, trajectory_of_tf
from datasets4d.sources.synthetic.render import render_episode
from datasets4d.testing.bags import write_tabletop_bag
from datasets4d.testing.ros import encode_compressed_depth

EVO = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "bags" / "evo"
FPS = 10.0
PNG = {"rgb": {"codec": "png"}}
KEPT = [0, 1, 2, 4, 5]  # cam1 loses its frame 3, so the sync drops reference frame 3


@pytest.fixture(scope="module")
def rendered():
    return {
        "cam0": list(render_episode(3, num_frames=6, width=64, height=48, fps=FPS).frames),
        "cam1": list(render_episode(4, num_frames=6, width=64, height=48, fps=FPS).frames),
    }


def bag_path(tmp_path: Path, storage: str, name: str = "tt") -> str:
    return str(tmp_path / (f"{name}.bag" if storage == "ros1" else f"{name}_{storage}"))


def ingest(paths, ds, **opts):
    return d4d.ingest([str(p) for p in paths], str(ds), columns=PNG, progress=False, **opts)


def mm(depth):
    return np.rint(depth * 1000.0) / 1000.0


@pytest.mark.parametrize("storage", ["ros1", "sqlite3", "mcap"])
def test_bag_ingests_frame_exact(tmp_path, rendered, storage):
    path = bag_path(tmp_path, storage)
    write_tabletop_bag(
        path, storage, rendered, FPS, encodings={"cam1": "bgr8"}, drop={"cam1": [3]}, compress=storage == "ros1"
    )
    res = ingest([path], tmp_path / "ds")
    assert res.failures == [] and len(res.added) == 1
    ds = d4d.open_dataset(str(tmp_path / "ds"))
    ep = ds.episodes()[0]
    assert ep["source"] == "rosbag" and ep["cameras"] == ["cam0", "cam1"] and ep["num_frames"] == 5
    assert ep["fps"] == pytest.approx(FPS)
    meta = json.loads(ep["meta"])
    assert meta["storage"] == {"ros1": "ros1", "sqlite3": "ros2-sqlite3", "mcap": "ros2-mcap"}[storage]
    assert meta["cameras"]["cam1"]["topic"] == "/cam1/image_raw" and meta["cameras"]["cam1"]["encoding"] == "bgr8"
    assert meta["cameras"]["cam0"]["depth_topic"] == "/cam0/depth/image_raw"
    assert meta["pose"]["fixed_frame"] == "world"
    assert meta["pose"]["frames"]["cam0"] == ["cam0_optical_frame", "cam0_link", "world"]
    assert meta["state_names"][0] == "gripper_x"
    sync = meta["sync"]
    assert sync["frames"] == 5 and sync["dropped_frames"] == 1
    assert sync["unmatched_by_stream"]["/cam1/image_raw"] == 1
    assert sync["unused_messages"]["/joint_states"] == 7  # 12 published: 6 in-between + the one of the dropped frame
    assert sync["max_offset_s"]["/cam1/image_raw"] == pytest.approx(0.003)
    for cam in ("cam0", "cam1"):
        w = ds.read_window(0, cam, 0, 5, ["rgb", "depth", "pose", "intrinsics", "state", "timestamp"])
        truth = [rendered[cam][i] for i in KEPT]
        assert all(np.array_equal(w["rgb"][k], f.rgb) for k, f in enumerate(truth))
        exp_depth = np.stack([f.depth if cam == "cam0" else mm(f.depth) for f in truth])  # cam1 is 16UC1 (mm)
        assert np.abs(w["depth"] - exp_depth).max() <= 0.0005 + 1e-6
        assert np.abs(w["pose"] - np.stack([f.pose for f in truth])).max() < 1e-9
        assert np.allclose(w["intrinsics"], np.stack([f.intrinsics for f in truth]), atol=1e-5)
        assert np.array_equal(w["state"], np.stack([rendered["cam0"][i].state for i in KEPT]))
        assert np.allclose(w["timestamp"], np.array(KEPT) / FPS)
    assert d4d.verify(str(tmp_path / "ds"), full=True).ok


def test_compressed_images_and_compressed_depth(tmp_path, rendered):
    path = bag_path(tmp_path, "sqlite3")
    write_tabletop_bag(
        path,
        "sqlite3",
        rendered,
        FPS,
        encodings={"cam0": "png", "cam1": "jpeg"},
        depth_encodings={"cam0": "compressedDepth/32FC1", "cam1": "compressedDepth/16UC1"},
    )
    res = ingest([path], tmp_path / "ds")
    assert res.failures == []
    ds = d4d.open_dataset(str(tmp_path / "ds"))
    assert ds.episodes()[0]["num_frames"] == 6
    w0 = ds.read_window(0, "cam0", 0, 6, ["rgb", "depth"])
    w1 = ds.read_window(0, "cam1", 0, 6, ["rgb", "depth"])
    d0 = np.stack([f.depth for f in rendered["cam0"]])
    assert all(np.array_equal(w0["rgb"][i], f.rgb) for i, f in enumerate(rendered["cam0"]))  # png: lossless
    # inverse-depth quantisation (quantA = 100 * 101): one step is d^2 / quantA metres
    assert np.all(np.abs(w0["depth"] - d0) <= d0**2 / (100 * 101) + 0.0005 + 1e-6)
    mse = np.mean((w1["rgb"].astype(float) - np.stack([f.rgb for f in rendered["cam1"]])) ** 2)
    assert 10 * np.log10(255**2 / mse) > 28  # jpeg
    assert np.abs(w1["depth"] - mm(np.stack([f.depth for f in rendered["cam1"]]))).max() <= 1e-6
    meta = json.loads(ds.episodes()[0]["meta"])
    assert meta["cameras"]["cam0"]["depth_encoding"] == "32FC1; compressedDepth png"


def test_compressed_depth_layout():
    depth = np.array([[0.0, 0.5, 1.0], [2.0, 4.5, 12.0]], np.float32)
    fmt, data = encode_compressed_depth(depth, "32FC1", depth_max=10.0)
    assert fmt == "32FC1; compressedDepth png" and data[12:16] == b"\x89PNG"  # 12-byte header, then the PNG
    back = decode_compressed_depth(fmt, np.frombuffer(data, np.uint8))
    assert back[0, 0] == 0 and back[1, 2] == 0  # invalid and beyond depth_max stay invalid
    assert np.allclose(back[depth > 0][:4], depth[(depth > 0) & (depth < 10)], rtol=2e-3)
    fmt16, data16 = encode_compressed_depth(depth, "16UC1")
    assert np.array_equal(
        decode_compressed_depth(fmt16, np.frombuffer(data16, np.uint8)), np.clip(mm(depth), 0, 65.535)
    )


def test_raw_image_encodings_and_row_padding():
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    padded = np.zeros((2, 12), np.uint8)
    padded[:, :9] = rgb.reshape(2, 9)
    assert np.array_equal(decode_raw_image("rgb8", 2, 3, 12, padded.ravel()), rgb)
    assert np.array_equal(decode_raw_image("bgr8", 2, 3, 9, rgb[..., ::-1].copy().ravel()), rgb)
    rgba = np.concatenate([rgb, np.full((2, 3, 1), 7, np.uint8)], axis=2)
    assert np.array_equal(decode_raw_image("rgba8", 2, 3, 12, rgba.ravel()), rgb)
    assert np.array_equal(
        decode_raw_image("mono8", 2, 3, 3, rgb[..., 0].copy().ravel()), np.repeat(rgb[..., :1], 3, axis=2)
    )
    be = np.array([[1000, 2500]], ">u2")
    assert np.allclose(decode_raw_image("16UC1", 1, 2, 4, be.view(np.uint8).ravel(), bigendian=True), [[1.0, 2.5]])
    f = np.array([[np.nan, 1.25, -1.0]], "<f4")
    assert np.array_equal(decode_raw_image("32FC1", 1, 3, 12, f.view(np.uint8).ravel()), [[0.0, 1.25, 0.0]])
    with pytest.raises(SourceError, match="yuv422"):
        decode_raw_image("yuv422", 1, 1, 2, b"\0\0")


def test_tf_tree_interpolates_and_chains():
    tree = TfTree()
    T1, T2 = np.eye(4), np.eye(4)
    T2[:3, 3] = [2.0, 0, 0]
    tree.add(TransformRecord(0, "world", "base", T1))
    tree.add(TransformRecord(1_000_000_000, "world", "base", T2))
    mount = np.eye(4)
    mount[:3, 3] = [0, 0, 1]
    tree.add(TransformRecord(0, "base", "cam", mount), static=True)
    T = tree.lookup("world", "cam", 500_000_000)
    assert np.allclose(T[:3, 3], [1.0, 0, 1.0])
    assert tree.lookup("world", "cam", 2_000_000_000) is None  # no extrapolation by default
    with pytest.raises(SourceError, match="two parents"):
        tree.add(TransformRecord(0, "map", "base", T1))


def test_synchronise_reports_drops():
    ref = np.arange(5) * 0.1
    plan = synchronise("a", {"a": ref, "b": np.array([0.01, 0.1, 0.35, 0.4])}, 0.03)
    assert list(plan.keep) == [0, 1, 4] and list(plan.match["b"]) == [0, 1, 3]
    assert plan.report["unmatched_by_stream"] == {"b": 2} and plan.report["unused_messages"] == {"b": 1}


def test_topics_flag_picks_one_camera_and_tolerance(tmp_path, rendered):
    path = bag_path(tmp_path, "ros1")
    write_tabletop_bag(path, "ros1", rendered, FPS, drop={"cam1": [3]})
    res = ingest(
        [path], tmp_path / "ds", topics="/cam0/image_raw,/cam0/depth/image_raw,/cam0/camera_info", tolerance=0.01
    )
    assert res.failures == []
    ep = d4d.open_dataset(str(tmp_path / "ds")).episodes()[0]
    meta = json.loads(ep["meta"])
    assert ep["cameras"] == ["cam0"] and ep["num_frames"] == 6 and ep["state_dim"] == 0
    assert meta["sync"]["tolerance_s"] == 0.01 and meta["state_topic"] is None


# ----- the real evo bags: poses and tf ---------------------------------------------------------


def test_real_ros_example_bag_pose_topics():
    counts = {"groundtruth": 12765, "ORB-SLAM": 8362, "S-PTAM": 5439}
    for topic, n in counts.items():
        tr = read_trajectory(str(EVO / "ROS_example.bag"), topic=topic)
        assert len(tr.times_ns) == n and tr.parent == topic
        assert np.all(np.diff(tr.times_ns) > 0)
        assert np.allclose(np.einsum("nij,nkj->nik", tr.poses[:, :3, :3], tr.poses[:, :3, :3]), np.eye(3), atol=1e-6)
    gt = read_trajectory(str(EVO / "ROS_example.bag"), topic="groundtruth").to_tum()
    assert gt[0, 0] == pytest.approx(1502792570.283404827)
    assert np.allclose(
        gt[0, 1:],
        [
            -0.004899939787714927,
            -0.01775981455685227,
            -0.013755318406774505,
            -0.0036862949370505883,
            -7.802442831383871e-05,
            0.0010617464008890892,
            0.9999926388911098,
        ],
    )


def test_real_tf_example_ros1_and_ros2_agree():
    a = read_trajectory(str(EVO / "tf_example.bag"), parent="odom", child="base_link")
    b = read_trajectory(str(EVO / "tf_example_ros2"), parent="odom", child="base_link")
    assert len(a.times_ns) == 517 and np.array_equal(a.times_ns, b.times_ns)
    assert np.abs(a.poses - b.poses).max() == 0
    assert np.all(np.diff(a.times_ns) > 0) and np.allclose(a.poses[:, 2, 3], 0)  # a ground robot
    tree = read_tf(RosbagLog(str(EVO / "tf_example.bag")))
    assert tree.parent == {"base_footprint": "odom", "base_link": "base_footprint"} and list(tree.static) == [
        "base_link"
    ]


def test_real_nav2_mcap_camera_chain_through_rosbags():
    log = RosbagLog(str(EVO / "nav2_turtlebot.mcap"))
    tr = trajectory_of_tf(log, "map", "oakd_rgb_camera_optical_frame")
    assert len(tr.times_ns) == 3522 and np.all(np.diff(tr.times_ns) > 0)
    R = tr.poses[0, :3, :3]
    assert np.allclose(R[:, 1], [0, 0, -1], atol=1e-6)  # optical frame: image y axis points down in the world


def test_bags_without_images_are_skipped_with_one_message(tmp_path):
    res = ingest([EVO / "tf_example.bag", EVO / "ROS_example.bag", EVO / "tf_example_ros2"], tmp_path / "ds")
    assert res.added == [] and len(res.failures) == 3
    assert res.failures[0] == (
        f"no image topic in {EVO / 'tf_example.bag'}; topics: /tf (tf2_msgs/msg/TFMessage), "
        "/tf_static (tf2_msgs/msg/TFMessage)"
    )
    assert "ROS_example.bag; topics: ORB-SLAM (geometry_msgs/msg/PoseStamped)" in res.failures[1]


# ----- bad input -------------------------------------------------------------------------------


def flip_middle(path: Path, n: int = 64) -> None:
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid : mid + n] = bytes(b ^ 0xFF for b in data[mid : mid + n])
    path.write_bytes(bytes(data))


def test_corrupt_chunk_skips_that_bag_only(tmp_path, rendered):
    good, bad = tmp_path / "good.bag", tmp_path / "bad.bag"
    write_tabletop_bag(str(good), "ros1", rendered, FPS, compress=True)
    write_tabletop_bag(str(bad), "ros1", rendered, FPS, compress=True, t0_ns=1_800_000_000 * 10**9)
    flip_middle(bad)
    res = ingest([good, bad], tmp_path / "ds")
    assert len(res.added) == 1 and len(res.failures) == 1
    msg = res.failures[0]
    assert msg.startswith(f"{bad}: damaged data") and "in the chunk at byte" in msg and "/cam" in msg
    assert "\n" not in msg
    ds = d4d.open_dataset(str(tmp_path / "ds"))
    assert [e["source_uri"] for e in ds.episodes()] == [str(good)] and ds.num_rows == 12
    assert d4d.verify(str(tmp_path / "ds")).ok
    with pytest.raises(SourceError, match="bad.bag: damaged data"):
        ingest([bad], tmp_path / "ds2", strict=True)


def test_corrupt_real_tf_bag_names_the_chunk(tmp_path):
    bad = tmp_path / "tf_example.bag"
    shutil.copy(EVO / "tf_example.bag", bad)
    flip_middle(bad)
    with pytest.raises(
        SourceError, match=r"tf_example.bag: damaged data after .* in the chunk at byte \d+ \(topics /tf"
    ):
        read_trajectory(str(bad), parent="odom", child="base_link")


def test_truncated_bag(tmp_path, rendered):
    path = tmp_path / "cut.bag"
    write_tabletop_bag(str(path), "ros1", rendered, FPS)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    res = ingest([path], tmp_path / "ds")
    assert res.added == [] and res.failures[0].startswith(f"{path}: cannot open bag")


@pytest.mark.parametrize("which", ["colour", "depth"])
def test_unsupported_encoding(tmp_path, rendered, which):
    path = bag_path(tmp_path, "sqlite3")
    kw = {"encodings": {"cam1": "yuv422"}} if which == "colour" else {"depth_encodings": {"cam0": "64FC1"}}
    write_tabletop_bag(path, "sqlite3", rendered, FPS, **kw)
    res = ingest([path], tmp_path / "ds")
    topic, enc = ("/cam1/image_raw", "yuv422") if which == "colour" else ("/cam0/depth/image_raw", "64FC1")
    assert res.added == [] and res.failures == [
        f"{path}: topic {topic} message 0 (log time +0.{'004' if which == 'colour' else '001'} s): "
        f"pixel encoding {enc!r} is not supported "
        "(supported: rgb8, bgr8, rgba8, bgra8, mono8, 8uc1, 8uc3, 16uc1, 32fc1)"
    ]
    with pytest.raises(SourceError, match=enc):
        ingest([path], tmp_path / "ds", strict=True)


def test_camera_without_camera_info(tmp_path, rendered):
    path = bag_path(tmp_path, "mcap")
    write_tabletop_bag(path, "mcap", rendered, FPS, camera_info={"cam0"})
    res = ingest([path], tmp_path / "ds")
    assert res.added == [] and res.failures == [
        f"{path}: camera topic /cam1/image_raw has no CameraInfo "
        "(none in /cam1 or with frame_id 'cam1_optical_frame'); "
        "pass --intrinsics fx,fy,cx,cy to use it anyway"
    ]
    K = rendered["cam1"][0].intrinsics
    res = ingest([path], tmp_path / "ds", intrinsics=f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}")
    assert len(res.added) == 1
    ds = d4d.open_dataset(str(tmp_path / "ds"))
    assert np.allclose(ds.read_window(0, "cam1", 0, 2, ["intrinsics"])["intrinsics"], K, atol=1e-5)
    assert json.loads(ds.episodes()[0]["meta"])["cameras"]["cam1"]["intrinsics_from"] == "--intrinsics"


def test_image_that_fails_late_leaves_no_half_episode(tmp_path, rendered):
    """A PNG damaged in message 4 fails the episode after frames were written; none of its rows may stay.

    It decodes fine in the first pass, which decodes message 0 only.
    """
    good, bad = bag_path(tmp_path, "sqlite3", "good"), bag_path(tmp_path, "sqlite3", "bad")
    for p, t0 in ((good, 1_700_000_000), (bad, 1_800_000_000)):
        write_tabletop_bag(p, "sqlite3", rendered, FPS, encodings={"cam0": "png"}, t0_ns=t0 * 10**9)
    db = next(Path(bad).glob("*.db3"))
    con = sqlite3.connect(db)
    topic_id = con.execute("select id from topics where name = '/cam0/image_raw/compressed'").fetchone()[0]
    mid, blob = con.execute(
        "select id, data from messages where topic_id = ? order by timestamp limit 1 offset 4", (topic_id,)
    ).fetchone()
    blob = bytearray(blob)
    blob[len(blob) // 2 : len(blob) // 2 + 32] = bytes(32)
    con.execute("update messages set data = ? where id = ?", (bytes(blob), mid))
    con.commit()
    con.close()
    res = ingest([bad, good], tmp_path / "ds")
    assert len(res.added) == 1 and len(res.failures) == 1
    assert res.failures[0].startswith(f"{bad}: topic /cam0/image_raw/compressed message 4 (log time +0.401 s)")
    ds = d4d.open_dataset(str(tmp_path / "ds"))
    assert ds.num_rows == 12 and [e["source_uri"] for e in ds.episodes()] == [good]
    assert d4d.verify(str(tmp_path / "ds"), full=True).ok


def test_reingest_is_a_noop_and_cli_error_line(tmp_path, rendered, capsys):
    path = bag_path(tmp_path, "ros1")
    write_tabletop_bag(path, "ros1", rendered, FPS)
    assert len(ingest([path], tmp_path / "ds").added) == 1
    assert ingest([path], tmp_path / "ds").skipped_duplicates == 1
    from datasets4d.cli.main import main

    rc = main(["ingest", str(EVO / "tf_example.bag"), "--into", str(tmp_path / "ds")])
    err = capsys.readouterr().err
    assert rc != 0 and "no image topic in" in err and "Traceback" not in err
    with pytest.raises(D4DError):
        ingest([EVO / "tf_example.bag"], tmp_path / "ds", strict=True)
