"""ROS messages from numpy, for writing real test inputs (bags, MCAP files, zenoh CDR samples).

:class:`MessageBuilder` makes sensor_msgs / tf2_msgs messages with a rosbags typestore (ROS 1 or
ROS 2); :func:`encode_compressed_depth` is the inverse of the compressedDepth decoder.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from datasets4d.util.geometry import matrix_to_quat

#: Joint names of the tabletop gripper state (datasets4d.sources.synthetic.scene.gripper_state: x, y, z, yaw, opening).
TABLETOP_JOINTS = ["gripper_x", "gripper_y", "gripper_z", "gripper_yaw", "gripper_opening"]


def encode_compressed_depth(
    depth_m: np.ndarray, encoding: str = "32FC1", depth_max: float = 10.0, quantization: float = 100.0
) -> tuple[str, bytes]:
    """Depth in metres as compressed_depth_image_transport encodes it: (format string, data).

    The inverse of ``datasets4d.sources.ros.images.decode_compressed_depth``.
    """
    depth_m = np.asarray(depth_m, np.float32)
    if encoding.upper() == "16UC1":
        q = np.clip(np.rint(depth_m * 1000.0), 0, 65535).astype(np.uint16)
        header = np.array([0], "<i4").tobytes() + np.zeros(2, "<f4").tobytes()
    else:
        a = np.float32(quantization * (quantization + 1.0))
        b = np.float32(1.0 - a / depth_max)
        with np.errstate(divide="ignore"):
            q = np.where((depth_m > 0) & (depth_m < depth_max), a / depth_m + b, 0).astype(np.uint16)
        header = np.array([0], "<i4").tobytes() + np.array([a, b], "<f4").tobytes()
    ok, png = cv2.imencode(".png", q)
    assert ok
    return f"{encoding.upper()}; compressedDepth png", header + png.tobytes()


def _pixels(array: np.ndarray, encoding: str) -> np.ndarray:
    """The pixels of an Image of `encoding` from an RGB uint8 image or a depth image in metres."""
    enc = encoding.lower()
    a = np.asarray(array)
    if enc == "bgr8":
        return a[..., ::-1]
    if enc == "rgba8":
        return np.concatenate([a, np.full(a.shape[:2] + (1,), 255, np.uint8)], axis=2)
    if enc == "mono8":
        return a if a.ndim == 2 else a[..., 0]
    if enc == "16uc1":
        return np.clip(np.rint(a * 1000.0), 0, 65535).astype("<u2")
    if enc == "32fc1":
        return a.astype("<f4")
    return a  # rgb8, or any other encoding: the caller's raw bytes, as is (e.g. to test unsupported ones)


class MessageBuilder:
    """Builds sensor_msgs / tf2_msgs messages from numpy with a rosbags typestore (ROS 1 or ROS 2).

    `serialize` gives ROS 1 wire bytes for a ROS 1 store and CDR for a ROS 2 store.
    """

    def __init__(self, typestore: Any) -> None:
        self.ts = typestore
        if "tf2_msgs/msg/TFMessage" not in typestore.types:  # the ROS 1 Noetic store lacks tf2_msgs
            from rosbags.typesys import get_types_from_msg

            typestore.register(
                get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
            )
        self.T = typestore.types
        self.ros1 = "seq" in self.T["std_msgs/msg/Header"].__dataclass_fields__

    def header(self, stamp: int, frame_id: str) -> Any:
        """std_msgs/Header at `stamp` (ns)."""
        t = self.T["builtin_interfaces/msg/Time"](sec=stamp // 1_000_000_000, nanosec=stamp % 1_000_000_000)
        if self.ros1:
            return self.T["std_msgs/msg/Header"](seq=0, stamp=t, frame_id=frame_id)
        return self.T["std_msgs/msg/Header"](stamp=t, frame_id=frame_id)

    def image(self, array: np.ndarray, encoding: str, stamp: int, frame_id: str) -> Any:
        """rgb8/bgr8/rgba8/mono8 from an RGB uint8 image; 16UC1 (mm) / 32FC1 (m) from depth in metres."""
        px = np.ascontiguousarray(_pixels(array, encoding))
        h, w = px.shape[:2]
        return self.T["sensor_msgs/msg/Image"](
            header=self.header(stamp, frame_id),
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=0,
            step=px.nbytes // h,
            data=px.view(np.uint8).ravel(),
        )

    def compressed_image(self, fmt: str, data: bytes, stamp: int, frame_id: str) -> Any:
        """sensor_msgs/CompressedImage of already-compressed `data`."""
        return self.T["sensor_msgs/msg/CompressedImage"](
            header=self.header(stamp, frame_id), format=fmt, data=np.frombuffer(data, np.uint8).copy()
        )

    def camera_info(self, K: np.ndarray, width: int, height: int, stamp: int, frame_id: str) -> Any:
        """sensor_msgs/CameraInfo of K (plumb_bob, no distortion)."""
        K = np.asarray(K, np.float64).reshape(3, 3)
        P = np.zeros((3, 4))
        P[:, :3] = K
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        arrays = {"d": np.zeros(5), "k": K.ravel(), "r": np.eye(3).ravel(), "p": P.ravel()}
        if self.ros1:
            arrays = {k.upper(): v for k, v in arrays.items()}
        return self.T["sensor_msgs/msg/CameraInfo"](
            header=self.header(stamp, frame_id),
            height=height,
            width=width,
            distortion_model="plumb_bob",
            binning_x=0,
            binning_y=0,
            roi=roi,
            **arrays,
        )

    def joint_state(self, names: list[str], position: np.ndarray, stamp: int) -> Any:
        """sensor_msgs/JointState of positions (no velocity or effort)."""
        pos = np.asarray(position, np.float64)
        return self.T["sensor_msgs/msg/JointState"](
            header=self.header(stamp, ""), name=list(names), position=pos, velocity=np.zeros(0), effort=np.zeros(0)
        )

    def _quaternion(self, R: np.ndarray) -> Any:
        q = matrix_to_quat(R)
        return self.T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))

    def transform(self, T: np.ndarray, stamp: int, parent: str, child: str) -> Any:
        """geometry_msgs/TransformStamped parent <- child of a 4x4 transform."""
        tr = self.T["geometry_msgs/msg/Transform"](
            translation=self.T["geometry_msgs/msg/Vector3"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            rotation=self._quaternion(T[:3, :3]),
        )
        return self.T["geometry_msgs/msg/TransformStamped"](
            header=self.header(stamp, parent), child_frame_id=child, transform=tr
        )

    def tf_message(self, transforms: list[Any]) -> Any:
        """tf2_msgs/TFMessage of TransformStamped messages."""
        return self.T["tf2_msgs/msg/TFMessage"](transforms=transforms)

    def pose_stamped(self, T: np.ndarray, stamp: int, frame_id: str) -> Any:
        """geometry_msgs/PoseStamped of a 4x4 pose in `frame_id`."""
        pose = self.T["geometry_msgs/msg/Pose"](
            position=self.T["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            orientation=self._quaternion(T[:3, :3]),
        )
        return self.T["geometry_msgs/msg/PoseStamped"](header=self.header(stamp, frame_id), pose=pose)

    def serialize(self, msg: Any) -> bytes:
        """ROS 1 wire bytes (ROS 1 store) or CDR (ROS 2 store)."""
        if self.ros1:
            return bytes(self.ts.serialize_ros1(msg, msg.__msgtype__))
        return bytes(self.ts.serialize_cdr(msg, msg.__msgtype__))
