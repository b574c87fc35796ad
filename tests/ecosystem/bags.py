"""ROS bags written with rosbags as the RealSense ROS driver (realsense2_camera 4.x) records them: its
topic names, encodings (rgb8 colour, 16UC1 aligned depth in mm, mono8 rectified infrared pair whose
right camera_info carries ``P[3] = -fx * baseline``), a 200 Hz IMU and the static tf tree. Messages
are built here straight from the type store, independently of host.export."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from rosbags.typesys import Stores, get_typestore

TS = get_typestore(Stores.ROS2_HUMBLE)
T = TS.types
T0 = 1_765_000_000_000_000_000
BASELINE_M = 0.038


def _header(t_ns: int, frame: str):
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id=frame
    )


def ros_image(t_ns: int, frame: str, array: np.ndarray, encoding: str):
    data = np.ascontiguousarray(array)
    step = data.shape[1] * data.itemsize * (1 if data.ndim == 2 else data.shape[2])
    return T["sensor_msgs/msg/Image"](
        header=_header(t_ns, frame),
        height=data.shape[0],
        width=data.shape[1],
        encoding=encoding,
        is_bigendian=0,
        step=step,
        data=data.view(np.uint8).reshape(-1),
    )


def ros_info(t_ns: int, frame: str, k: dict, tx: float = 0.0):
    fx, fy, cx, cy = k["fx"], k["fy"], k["cx"], k["cy"]
    return T["sensor_msgs/msg/CameraInfo"](
        header=_header(t_ns, frame),
        height=k["height"],
        width=k["width"],
        distortion_model="plumb_bob",
        d=np.zeros(5),
        k=np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], float),
        r=np.eye(3).reshape(-1),
        p=np.array([fx, 0, cx, tx, 0, fy, cy, 0, 0, 0, 1, 0], float),
        binning_x=0,
        binning_y=0,
        roi=T["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        ),
    )


def _tf(parent: str, child: str, xyz, quat_xyzw):
    v = T["geometry_msgs/msg/Vector3"](x=xyz[0], y=xyz[1], z=xyz[2])
    q = T["geometry_msgs/msg/Quaternion"](x=quat_xyzw[0], y=quat_xyzw[1], z=quat_xyzw[2], w=quat_xyzw[3])
    return T["geometry_msgs/msg/TransformStamped"](
        header=_header(T0, parent),
        child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](translation=v, rotation=q),
    )


def _imu(t_ns: int):
    v = T["geometry_msgs/msg/Vector3"]
    return T["sensor_msgs/msg/Imu"](
        header=_header(t_ns, "camera_imu_optical_frame"),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=np.array([-1.0] + [0.0] * 8),
        angular_velocity=v(x=0.001, y=-0.002, z=0.0),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=v(x=0.0, y=9.81, z=0.05),
        linear_acceleration_covariance=np.zeros(9),
    )


def half(pair: dict) -> tuple[np.ndarray, np.ndarray, dict]:
    """The stems pair at half resolution (cheaper to match), as grey infrared eyes, with its intrinsics."""
    k = pair["intrinsics"]
    left = cv2.cvtColor(
        cv2.resize(pair["left"], None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2GRAY
    )
    right = cv2.cvtColor(
        cv2.resize(pair["right"], None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2GRAY
    )
    intr = {
        "width": left.shape[1],
        "height": left.shape[0],
        "fx": k["fx"] / 2,
        "fy": k["fy"] / 2,
        "cx": (k["cx"] + 0.5) / 2 - 0.5,
        "cy": (k["cy"] + 0.5) / 2 - 0.5,
    }
    return left, right, intr


def write_realsense_bag(
    path: Path, pair: dict, sets: int = 2, storage: str = "sqlite3", skew_ns: int = 3_000_000
) -> dict:
    """A ROS 2 bag of ``sets`` frame sets; infra2 lags infra1 by ``skew_ns`` (the driver stamps each
    stream separately). Returns what was written, for the checks."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    left, right, k = half(pair)
    colour = cv2.cvtColor(cv2.resize(pair["left"], (k["width"], k["height"])), cv2.COLOR_BGR2RGB)
    depth = np.full((k["height"], k["width"]), 400, np.uint16)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    topics = {
        "/camera/color/image_raw": "sensor_msgs/msg/Image",
        "/camera/color/camera_info": "sensor_msgs/msg/CameraInfo",
        "/camera/aligned_depth_to_color/image_raw": "sensor_msgs/msg/Image",
        "/camera/aligned_depth_to_color/camera_info": "sensor_msgs/msg/CameraInfo",
        "/camera/infra1/image_rect_raw": "sensor_msgs/msg/Image",
        "/camera/infra1/camera_info": "sensor_msgs/msg/CameraInfo",
        "/camera/infra2/image_rect_raw": "sensor_msgs/msg/Image",
        "/camera/infra2/camera_info": "sensor_msgs/msg/CameraInfo",
        "/camera/imu": "sensor_msgs/msg/Imu",
        "/tf_static": "tf2_msgs/msg/TFMessage",
        "/rosout": "rcl_interfaces/msg/Log",
    }
    imu_count = 0
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        conns = {t: writer.add_connection(t, m, typestore=TS) for t, m in topics.items()}

        def put(topic, t_ns, msg):
            writer.write(conns[topic], t_ns, TS.serialize_cdr(msg, topics[topic]))

        static = [
            _tf("camera_link", "camera_color_frame", (0.0, 0.015, 0.0), (0, 0, 0, 1)),
            _tf("camera_color_frame", "camera_color_optical_frame", (0, 0, 0), (-0.5, 0.5, -0.5, 0.5)),
            _tf("camera_link", "camera_infra1_frame", (0.0, 0.0, 0.0), (0, 0, 0, 1)),
            _tf("camera_infra1_frame", "camera_infra1_optical_frame", (0, 0, 0), (-0.5, 0.5, -0.5, 0.5)),
        ]
        put("/tf_static", T0, T["tf2_msgs/msg/TFMessage"](transforms=static))
        for n in range(sets):
            t = T0 + 10_000_000 + n * 33_333_333
            for i in range(7):  # IMU between the frames
                put("/camera/imu", t - 16_000_000 + i * 5_000_000, _imu(t - 16_000_000 + i * 5_000_000))
                imu_count += 1
            put(
                "/camera/color/image_raw",
                t + 1_000_000,
                ros_image(t + 1_000_000, "camera_color_optical_frame", colour, "rgb8"),
            )
            put(
                "/camera/color/camera_info",
                t + 1_000_000,
                ros_info(t + 1_000_000, "camera_color_optical_frame", k),
            )
            put(
                "/camera/aligned_depth_to_color/image_raw",
                t + 1_000_000,
                ros_image(t + 1_000_000, "camera_color_optical_frame", depth, "16UC1"),
            )
            put(
                "/camera/aligned_depth_to_color/camera_info",
                t + 1_000_000,
                ros_info(t + 1_000_000, "camera_color_optical_frame", k),
            )
            put(
                "/camera/infra1/image_rect_raw", t, ros_image(t, "camera_infra1_optical_frame", left, "mono8")
            )
            put("/camera/infra1/camera_info", t, ros_info(t, "camera_infra1_optical_frame", k))
            put(
                "/camera/infra2/image_rect_raw",
                t + skew_ns,
                ros_image(t + skew_ns, "camera_infra2_optical_frame", right, "mono8"),
            )
            put(
                "/camera/infra2/camera_info",
                t + skew_ns,
                ros_info(t + skew_ns, "camera_infra2_optical_frame", k, -k["fx"] * BASELINE_M),
            )
    return {
        "intrinsics": k,
        "imu": imu_count,
        "sets": sets,
        "left": left,
        "right": right,
        "colour": colour,
        "depth": depth,
    }
