"""Plain MCAP files that are not ROS: Foxglove's own schemas in JSON encoding (``foxglove.RawImage``,
``CompressedImage``, ``CameraCalibration``, ``FrameTransform(s)``; https://docs.foxglove.dev/docs/sdk/schemas),
read with the ``mcap`` library and handed on as their ROS 2 twins, so the importer treats both alike."""

from __future__ import annotations

import base64
import json
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, BinaryIO

import numpy as np

from host.export.ros_messages import header, transform_stamped, typestore

# Foxglove schema -> the ROS 2 type it becomes
SUPPORTED = {
    "foxglove.RawImage": "sensor_msgs/msg/Image",
    "foxglove.CompressedImage": "sensor_msgs/msg/CompressedImage",
    "foxglove.CameraCalibration": "sensor_msgs/msg/CameraInfo",
    "foxglove.FrameTransform": "tf2_msgs/msg/TFMessage",
    "foxglove.FrameTransforms": "tf2_msgs/msg/TFMessage",
}


@dataclass(frozen=True)
class Connection:
    id: int
    topic: str
    msgtype: str
    schema: str


class FoxgloveJsonReader:
    """The slice of rosbags' AnyReader the importer uses (connections, messages, deserialize)."""

    def __init__(self, handle: BinaryIO):
        from mcap.reader import make_reader

        self._handle = handle
        self._reader = make_reader(handle)
        summary = self._reader.get_summary()
        if summary is None:
            raise ValueError("the MCAP file has no summary section (truncated?)")
        self.connections = []
        for ch in summary.channels.values():
            schema = summary.schemas[ch.schema_id].name if ch.schema_id in summary.schemas else ""
            readable = ch.message_encoding == "json" and schema in SUPPORTED
            # other channels stay listed (under their own schema and encoding) and are reported unused
            msgtype = SUPPORTED[schema] if readable else f"{schema or 'no schema'} ({ch.message_encoding})"
            self.connections.append(Connection(ch.id, ch.topic, msgtype, schema))
        self._by_id = {c.id: c for c in self.connections}

    def messages(self, connections: list[Connection]) -> Iterator[tuple[Connection, int, bytes]]:
        topics = [c.topic for c in connections]
        if not topics:
            return
        for _schema, channel, message in self._reader.iter_messages(topics=topics, log_time_order=True):
            conn = self._by_id.get(channel.id)
            if conn is not None:
                yield conn, int(message.log_time), message.data

    def deserialize(self, raw: bytes, msgtype: str) -> Any:
        data = json.loads(raw)
        if msgtype == "tf2_msgs/msg/TFMessage":
            items = data.get("transforms", [data])
            return typestore().types[msgtype](transforms=[_transform(t) for t in items])
        return _CONVERT[msgtype](data)

    def close(self) -> None:
        self._handle.close()


def _ns(stamp: dict | None) -> int:
    stamp = stamp or {}
    return int(stamp.get("sec", 0)) * 1_000_000_000 + int(stamp.get("nsec", 0))


def _bytes(data: dict) -> np.ndarray:
    return np.frombuffer(base64.b64decode(data.get("data", "")), np.uint8)


def _image(data: dict) -> Any:
    return typestore().types["sensor_msgs/msg/Image"](
        header=header(_ns(data.get("timestamp")), data.get("frame_id", "")),
        height=int(data["height"]),
        width=int(data["width"]),
        encoding=str(data["encoding"]),
        is_bigendian=0,
        step=int(data["step"]),
        data=_bytes(data),
    )


def _compressed(data: dict) -> Any:
    return typestore().types["sensor_msgs/msg/CompressedImage"](
        header=header(_ns(data.get("timestamp")), data.get("frame_id", "")),
        format=str(data.get("format", "")),
        data=_bytes(data),
    )


def _calibration(data: dict) -> Any:
    types = typestore().types
    roi = types["sensor_msgs/msg/RegionOfInterest"](
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    return types["sensor_msgs/msg/CameraInfo"](
        header=header(_ns(data.get("timestamp")), data.get("frame_id", "")),
        height=int(data["height"]),
        width=int(data["width"]),
        distortion_model=str(data.get("distortion_model", "")),
        d=np.asarray(data.get("D", []), float),
        k=np.asarray(data["K"], float),
        r=np.asarray(data.get("R", np.eye(3).reshape(-1)), float),
        p=np.asarray(data.get("P", [0.0] * 12), float),
        binning_x=0,
        binning_y=0,
        roi=roi,
    )


def _transform(item: dict) -> Any:
    from scipy.spatial.transform import Rotation

    t, q = item.get("translation", {}), item.get("rotation", {})
    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_quat(
        [q.get("x", 0), q.get("y", 0), q.get("z", 0), q.get("w", 1)]
    ).as_matrix()
    matrix[:3, 3] = [t.get("x", 0.0), t.get("y", 0.0), t.get("z", 0.0)]
    return transform_stamped(
        _ns(item.get("timestamp")), item["parent_frame_id"], item["child_frame_id"], matrix
    )


_CONVERT = {
    "sensor_msgs/msg/Image": _image,
    "sensor_msgs/msg/CompressedImage": _compressed,
    "sensor_msgs/msg/CameraInfo": _calibration,
}


def mcap_profile(path) -> str | None:
    """The profile of an MCAP file's header ("ros2", "ros1", "" ...), None when it is not MCAP."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as handle:
            return make_reader(handle).get_header().profile
    except Exception:  # not MCAP or damaged: the ROS reader reports it in its own words
        return None
