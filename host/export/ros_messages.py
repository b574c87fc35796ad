"""ROS 2 messages (CDR, definitions from rosbags' Humble type store) of PhenoRig data: images,
camera_info, tf, joint states, point clouds, meshes as triangle-list markers, logs and JSON strings.
Foxglove, rosbags, mcap-ros2 and ros2 bag all read these as they are."""

from __future__ import annotations

from functools import cache
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation


@cache
def typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def msgdef(msgtype: str) -> str:
    return typestore().generate_msgdef(msgtype, ros_version=2)[0]


def serialize(msg: Any) -> bytes:
    return bytes(typestore().serialize_cdr(msg, msg.__msgtype__))


def _t(name: str) -> Any:
    return typestore().types[name]


def stamp(t_ns: int) -> Any:
    return _t("builtin_interfaces/msg/Time")(
        sec=int(t_ns // 1_000_000_000), nanosec=int(t_ns % 1_000_000_000)
    )


def header(t_ns: int, frame_id: str) -> Any:
    return _t("std_msgs/msg/Header")(stamp=stamp(t_ns), frame_id=frame_id)


_ENCODINGS = {("uint8", 3): "rgb8", ("uint8", 1): "mono8", ("uint16", 1): "mono16", ("float32", 1): "32FC1"}


def image(t_ns: int, frame_id: str, array: np.ndarray, depth: bool = False) -> Any:
    """sensor_msgs/Image: colour rgb8, grey mono8, depth 16UC1 (mm, REP 118), thermal 32FC1."""
    array = np.ascontiguousarray(array)
    channels = 1 if array.ndim == 2 else array.shape[2]
    encoding = "16UC1" if depth and array.dtype == np.uint16 else _ENCODINGS[(str(array.dtype), channels)]
    data = array.astype(array.dtype.newbyteorder("<"), copy=False).tobytes()
    return _t("sensor_msgs/msg/Image")(
        header=header(t_ns, frame_id),
        height=array.shape[0],
        width=array.shape[1],
        encoding=encoding,
        is_bigendian=0,
        step=array.shape[1] * channels * array.dtype.itemsize,
        data=np.frombuffer(data, np.uint8),
    )


def camera_info(t_ns: int, frame_id: str, intrinsics: dict, baseline_tx_m: float = 0.0) -> Any:
    """sensor_msgs/CameraInfo; a right stereo eye gets ``P[3] = -fx * baseline`` as ROS defines."""
    fx, fy, cx, cy = (float(intrinsics[k]) for k in ("fx", "fy", "cx", "cy"))
    dist = [float(v) for v in intrinsics.get("dist") or []]
    model = "plumb_bob" if len(dist) <= 5 else "rational_polynomial"
    dist = (dist + [0.0] * 5)[: max(5, len(dist))]
    roi = _t("sensor_msgs/msg/RegionOfInterest")(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return _t("sensor_msgs/msg/CameraInfo")(
        header=header(t_ns, frame_id),
        height=int(intrinsics["height"]),
        width=int(intrinsics["width"]),
        distortion_model=model,
        d=np.asarray(dist, np.float64),
        k=np.asarray([fx, 0, cx, 0, fy, cy, 0, 0, 1], np.float64),
        r=np.eye(3).reshape(-1),
        p=np.asarray([fx, 0, cx, -fx * baseline_tx_m, 0, fy, cy, 0, 0, 0, 1, 0], np.float64),
        binning_x=0,
        binning_y=0,
        roi=roi,
    )


def transform_stamped(t_ns: int, parent: str, child: str, parent_T_child: np.ndarray) -> Any:
    matrix = np.asarray(parent_T_child, float)
    q = Rotation.from_matrix(matrix[:3, :3]).as_quat()  # x, y, z, w
    vec = _t("geometry_msgs/msg/Vector3")(x=float(matrix[0, 3]), y=float(matrix[1, 3]), z=float(matrix[2, 3]))
    quat = _t("geometry_msgs/msg/Quaternion")(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))
    return _t("geometry_msgs/msg/TransformStamped")(
        header=header(t_ns, parent),
        child_frame_id=child,
        transform=_t("geometry_msgs/msg/Transform")(translation=vec, rotation=quat),
    )


def tf_message(transforms: list) -> Any:
    return _t("tf2_msgs/msg/TFMessage")(transforms=transforms)


def joint_state(t_ns: int, positions: dict[str, float]) -> Any:
    names = sorted(positions)
    return _t("sensor_msgs/msg/JointState")(
        header=header(t_ns, ""),
        name=names,
        position=np.asarray([positions[n] for n in names], np.float64),
        velocity=np.zeros(0),
        effort=np.zeros(0),
    )


def point_cloud(t_ns: int, frame_id: str, points: np.ndarray, colors: np.ndarray | None) -> Any:
    """sensor_msgs/PointCloud2: float32 x, y, z and, with colours, the packed ``rgb`` field Foxglove
    and RViz colour by."""
    field = _t("sensor_msgs/msg/PointField")
    fields = [field(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("xyz")]  # 7 = FLOAT32
    columns = [np.asarray(points, np.float32)]
    if colors is not None:
        rgb = np.asarray(colors, np.uint32)
        packed = (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]
        columns.append(packed.view(np.float32).reshape(-1, 1))
        fields.append(field(name="rgb", offset=12, datatype=7, count=1))
    data = np.ascontiguousarray(np.hstack(columns).astype("<f4"))
    return _t("sensor_msgs/msg/PointCloud2")(
        header=header(t_ns, frame_id),
        height=1,
        width=len(data),
        fields=fields,
        is_bigendian=False,
        point_step=4 * data.shape[1],
        row_step=4 * data.size,
        data=data.view(np.uint8).reshape(-1),
        is_dense=True,
    )


def mesh_marker(t_ns: int, frame_id: str, name: str, vertices: np.ndarray, faces: np.ndarray, colors) -> Any:
    """visualization_msgs/Marker TRIANGLE_LIST (type 11): three points per face, per-vertex colours."""
    point, color = _t("geometry_msgs/msg/Point"), _t("std_msgs/msg/ColorRGBA")
    corners = np.asarray(vertices, float)[np.asarray(faces, int).reshape(-1)]
    rgba = np.full((len(corners), 4), 0.7)
    if colors is not None and len(colors) == len(vertices):
        rgba[:, :3] = np.asarray(colors, float)[np.asarray(faces, int).reshape(-1)][:, :3] / 255.0
    rgba[:, 3] = 1.0
    pose = _t("geometry_msgs/msg/Pose")(
        position=point(x=0.0, y=0.0, z=0.0),
        orientation=_t("geometry_msgs/msg/Quaternion")(x=0.0, y=0.0, z=0.0, w=1.0),
    )
    return _t("visualization_msgs/msg/Marker")(
        header=header(t_ns, frame_id),
        ns=name,
        id=0,
        type=11,
        action=0,
        pose=pose,
        scale=_t("geometry_msgs/msg/Vector3")(x=1.0, y=1.0, z=1.0),
        color=color(r=0.7, g=0.7, b=0.7, a=1.0),
        lifetime=_t("builtin_interfaces/msg/Duration")(sec=0, nanosec=0),
        frame_locked=False,
        points=[point(x=float(x), y=float(y), z=float(z)) for x, y, z in corners],
        colors=[color(r=float(r), g=float(g), b=float(b), a=float(a)) for r, g, b, a in rgba],
        texture_resource="",
        texture=_t("sensor_msgs/msg/CompressedImage")(
            header=header(t_ns, frame_id), format="", data=np.zeros(0, np.uint8)
        ),
        uv_coordinates=[],
        text="",
        mesh_resource="",
        mesh_file=_t("visualization_msgs/msg/MeshFile")(filename="", data=np.zeros(0, np.uint8)),
        mesh_use_embedded_materials=False,
    )


def log_message(t_ns: int, level: str, name: str, text: str) -> Any:
    """rcl_interfaces/Log (Foxglove's Log panel): levels DEBUG 10, INFO 20, WARN 30, ERROR 40."""
    levels = {"debug": 10, "info": 20, "warn": 30, "error": 40, "fatal": 50}
    return _t("rcl_interfaces/msg/Log")(
        stamp=stamp(t_ns), level=levels[level], name=name, msg=text, file="", function="", line=0
    )


def string(text: str) -> Any:
    return _t("std_msgs/msg/String")(data=text)


def compressed_png(t_ns: int, frame_id: str, png: bytes) -> Any:
    return _t("sensor_msgs/msg/CompressedImage")(
        header=header(t_ns, frame_id), format="png", data=np.frombuffer(png, np.uint8)
    )
