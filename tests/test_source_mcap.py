"""mcap source: MCAP files of rendered tabletop frames, written by the real mcap writers, ingest frame-exact.

The writers are mcap_ros2 for ROS 2 CDR, mcap.writer for Foxglove JSON and mcap_protobuf for
Foxglove protobuf; the real nav2_turtlebot.mcap is read for its poses and tf, and agrees with rosbags.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import datasets4d as d4d
from datasets4d.errors import SourceError
from datasets4d.sources.ros.bag import RosbagLog
from datasets4d.sources.ros.mcap import McapLog
from datasets4d.sources.ros.trajectory import read_mcap_trajectory, trajectory_of_tf, trajectory_of_topic
from datasets4d.sources.synthetic.render import render_episode
from datasets4d.testing.mcap import write_foxglove_json, write_ros2_mcap
from datasets4d.util.geometry import matrix_to_quat

EVO = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "bags" / "evo"
NAV2 = EVO / "nav2_turtlebot.mcap"
FPS = 10.0
T0 = 1_700_000_000 * 10**9
PERIOD = int(1e9 / FPS)
PNG = {"rgb": {"codec": "png"}}


@pytest.fixture(scope="module")
def frames():
    return list(render_episode(5, num_frames=5, width=64, height=48, fps=FPS).frames)


def ingest(paths, ds, **opts):
    return d4d.ingest([str(p) for p in paths], str(ds), columns=PNG, progress=False, **opts)


def check_dataset(ds_path, frames, depth_tol=0.0005 + 1e-6, state=True):
    ds = d4d.open_dataset(str(ds_path))
    ep = ds.episodes()[0]
    assert ep["source"] == "mcap" and ep["cameras"] == ["cam0"] and ep["num_frames"] == len(frames)
    w = ds.read_window(0, "cam0", 0, len(frames), ["rgb", "depth", "pose", "intrinsics", "state", "timestamp"])
    assert all(np.array_equal(w["rgb"][i], f.rgb) for i, f in enumerate(frames))
    assert np.abs(w["depth"] - np.stack([f.depth for f in frames])).max() <= depth_tol
    assert np.abs(w["pose"] - np.stack([f.pose for f in frames])).max() < 1e-9
    assert np.allclose(w["intrinsics"], np.stack([f.intrinsics for f in frames]), atol=1e-5)
    if state:
        assert np.array_equal(w["state"], np.stack([f.state for f in frames]))
    assert np.allclose(w["timestamp"], np.arange(len(frames)) / FPS)
    assert d4d.verify(str(ds_path), full=True).ok
    return ds


def test_ros2_cdr_mcap(tmp_path, frames):
    path = tmp_path / "ros2.mcap"
    write_ros2_mcap(path, frames)
    res = ingest([path], tmp_path / "ds")
    assert res.failures == [] and len(res.added) == 1
    ds = check_dataset(tmp_path / "ds", frames)
    meta = json.loads(ds.episodes()[0]["meta"])
    assert meta["storage"] == "mcap" and meta["state_topic"] == "/joint_states" and meta["sync"]["dropped_frames"] == 0


@pytest.mark.parametrize("compressed", [False, True])
def test_foxglove_json(tmp_path, frames, compressed):
    path = tmp_path / "fox.mcap"
    write_foxglove_json(path, frames, compressed)
    res = ingest([path], tmp_path / "ds")
    assert res.failures == []
    check_dataset(tmp_path / "ds", frames, state=False)


def test_foxglove_protobuf(tmp_path, frames):
    pytest.importorskip("foxglove_schemas_protobuf")
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from google.protobuf.timestamp_pb2 import Timestamp
    from mcap_protobuf.writer import Writer

    path = tmp_path / "fox_pb.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        for i, fr in enumerate(frames):
            t = T0 + i * PERIOD
            ts = Timestamp()
            ts.FromNanoseconds(t)
            w.write_message(
                "/cam0/image",
                RawImage(
                    timestamp=ts, frame_id="cam0", width=64, height=48, encoding="rgb8", step=192, data=fr.rgb.tobytes()
                ),
                log_time=t,
                publish_time=t,
            )
            w.write_message(
                "/cam0/depth",
                RawImage(
                    timestamp=ts,
                    frame_id="cam0",
                    width=64,
                    height=48,
                    encoding="16UC1",
                    step=128,
                    data=np.rint(fr.depth * 1000).astype("<u2").tobytes(),
                ),
                log_time=t,
                publish_time=t,
            )
            w.write_message(
                "/cam0/calibration",
                CameraCalibration(timestamp=ts, frame_id="cam0", width=64, height=48, K=fr.intrinsics.ravel().tolist()),
                log_time=t,
                publish_time=t,
            )
            tr = FrameTransform(timestamp=ts, parent_frame_id="world", child_frame_id="cam0")
            tr.translation.x, tr.translation.y, tr.translation.z = fr.pose[:3, 3].tolist()
            tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w = matrix_to_quat(fr.pose[:3, :3]).tolist()
            w.write_message("/tf", tr, log_time=t, publish_time=t)
        w.finish()
    res = ingest([path], tmp_path / "ds")
    assert res.failures == []
    ds = check_dataset(tmp_path / "ds", frames, depth_tol=0.0005 + 1e-6, state=False)
    assert json.loads(ds.episodes()[0]["meta"])["topics"]["/cam0/image"]["type"] == "foxglove.RawImage"


# ----- the real nav2 recording -----------------------------------------------------------------


def test_real_nav2_mcap_poses_and_tf():
    log = McapLog(str(NAV2))
    assert log.message_counts() == {"/odom": 2639, "/tf": 5422, "/tf_static": 1, "/amcl_pose": 135}
    odom = read_mcap_trajectory(str(NAV2), topic="/odom")
    assert (odom.parent, odom.child, len(odom.times_ns)) == ("odom", "base_link", 2639)
    assert np.all(np.diff(odom.times_ns) > 0)
    # the same file through rosbags' independent reader: identical
    other = trajectory_of_topic(RosbagLog(str(NAV2)), "/odom")
    assert np.array_equal(odom.times_ns, other.times_ns) and np.array_equal(odom.poses, other.poses)
    # /odom and the tf edge odom <- base_link carry the same poses at the same stamps
    tf = trajectory_of_tf(McapLog(str(NAV2)), "odom", "base_link")
    assert np.array_equal(tf.times_ns, odom.times_ns) and np.abs(tf.poses - odom.poses).max() < 1e-12
    cam = read_mcap_trajectory(str(NAV2), parent="map", child="oakd_rgb_camera_optical_frame")
    assert len(cam.times_ns) == 3522
    amcl = read_mcap_trajectory(str(NAV2), topic="/amcl_pose")
    assert (amcl.parent, len(amcl.times_ns)) == ("map", 135)
    # amcl's estimate of map <- base_link stays within a few cm of the tf chain
    base = read_mcap_trajectory(str(NAV2), parent="map", child="base_link")
    i = np.clip(np.searchsorted(base.times_ns, amcl.times_ns), 0, len(base.times_ns) - 1)
    assert np.median(np.linalg.norm(amcl.poses[:, :3, 3] - base.poses[i, :3, 3], axis=1)) < 0.1


def test_real_nav2_mcap_has_no_images(tmp_path):
    res = ingest([NAV2], tmp_path / "ds")
    assert res.added == [] and res.failures == [
        f"no image topic in {NAV2}; topics: /amcl_pose (geometry_msgs/msg/PoseWithCovarianceStamped), "
        "/odom (nav_msgs/msg/Odometry), "
        "/tf (tf2_msgs/msg/TFMessage), /tf_static (tf2_msgs/msg/TFMessage)"
    ]


# ----- bad input -------------------------------------------------------------------------------


def test_corrupt_mcap_chunk(tmp_path, frames):
    bad = tmp_path / "nav2.mcap"
    shutil.copy(NAV2, bad)
    data = bytearray(bad.read_bytes())
    mid = len(data) // 3
    data[mid : mid + 64] = bytes(b ^ 0xFF for b in data[mid : mid + 64])
    bad.write_bytes(bytes(data))
    with pytest.raises(SourceError, match=r"nav2.mcap: damaged data after the start, in the chunk at byte 58: "):
        read_mcap_trajectory(str(bad), topic="/odom")
    good, broken = tmp_path / "good.mcap", tmp_path / "broken.mcap"
    write_ros2_mcap(good, frames)
    write_ros2_mcap(broken, frames)
    data = bytearray(broken.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 64] = bytes(64)
    broken.write_bytes(bytes(data))
    res = ingest([broken, good], tmp_path / "ds", force=True)
    assert len(res.added) == 1 and len(res.failures) == 1 and res.failures[0].startswith(f"{broken}: ")
    assert d4d.open_dataset(str(tmp_path / "ds")).num_rows == len(frames)


def test_truncated_mcap(tmp_path, frames):
    path = tmp_path / "cut.mcap"
    write_ros2_mcap(path, frames)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    res = ingest([path], tmp_path / "ds")
    assert res.added == [] and res.failures[0].startswith(f"{path}: cannot open MCAP file")
