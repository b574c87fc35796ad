"""Which bag topics become which run streams, poses and series: a small TOML file, or defaults.

A mapping file (every key optional)::

    rig = "field"                  # the rig id of the imported run (default "imported")
    plan_kind = "burst"            # tells `host process` what the run is (burst: stereo stems)
    sync_tolerance_s = 0.02        # images closer than this in time form one frame set (one step)
    world_frame = "map"            # tf frame the camera poses are expressed in (default: the tf root)

    [[images]]                     # sensor_msgs/Image or CompressedImage topics
    topic = "/camera/color/image_raw"
    camera = "camera"
    stream = "color"               # color, left, right, depth, ir, thermal
    camera_info = "/camera/color/camera_info"   # default: the sibling camera_info topic
    depth_unit_m = 0.001           # integer depth images: metres per count (default mm, REP 118)

    [[series]]                     # IMU, odometry, joint states... kept as series/<name>.jsonl
    topic = "/camera/imu"
    name = "imu"

    [poses]
    turntable_joint = "turntable"  # sensor_msgs/JointState joint (rad) -> pose.turntable_deg
    gantry_joints = ["gantry_x", "gantry_y", "gantry_z"]   # prismatic joints (m) -> pose x/y/z_mm
    odometry_topic = "/odom"       # nav_msgs/Odometry -> pose x/y/z_mm and yaw_deg

Without ``[[images]]`` the images come from the default rules below (the topic names of the RealSense
ROS driver, stereo_image_proc and PhenoRig's own export); ``[[series]]`` defaults to every IMU,
odometry and joint-state topic.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from agent.errors import ConfigError

Stream = Literal["color", "left", "right", "depth", "ir", "thermal"]
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
SERIES_TYPES = ("sensor_msgs/msg/Imu", "nav_msgs/msg/Odometry", "sensor_msgs/msg/JointState")
_NAME = r"^[A-Za-z0-9_\-]+$"
_TOPIC = r"^/?[A-Za-z0-9_~{}/\-]+$"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


class ImageTopic(_Strict):
    topic: str = Field(pattern=_TOPIC, max_length=256)
    camera: str = Field(pattern=_NAME, max_length=64)
    stream: Stream
    camera_info: str | None = Field(default=None, pattern=_TOPIC, max_length=256)
    # what one count of an integer depth image is (REP 118: mm); e.g. 0.0001 for 0.1 mm units
    depth_unit_m: float = Field(default=0.001, gt=0.0, le=1.0)


class SeriesTopic(_Strict):
    topic: str = Field(pattern=_TOPIC, max_length=256)
    name: str = Field(pattern=_NAME, max_length=64)


class PoseSources(_Strict):
    turntable_joint: str | None = Field(default="turntable", max_length=128)
    gantry_joints: list[str] = Field(default=["gantry_x", "gantry_y", "gantry_z"], min_length=3, max_length=3)
    odometry_topic: str | None = Field(default=None, pattern=_TOPIC, max_length=256)


class BagMapping(_Strict):
    rig: str = Field(default="imported", pattern=_NAME, max_length=64)
    plan_kind: str | None = Field(default=None, pattern=_NAME, max_length=32)
    sync_tolerance_s: float = Field(default=0.02, gt=0.0, le=5.0)
    world_frame: str | None = Field(default=None, max_length=128)
    images: list[ImageTopic] = Field(default=[], max_length=64)
    series: list[SeriesTopic] | None = Field(default=None, max_length=64)
    poses: PoseSources = PoseSources()


def load_mapping(path: str | Path | None) -> BagMapping:
    """The mapping of a TOML file (None: the defaults); bad files raise ConfigError in one line."""
    if path is None:
        return BagMapping()
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"mapping {path}", [("", f"cannot read: {exc}")]) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"mapping {path}", [("", f"not TOML: {exc}")]) from None
    try:
        return BagMapping.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise ConfigError(f"mapping {path}", [(where, first["msg"])]) from None  # the first, in one line


# (pattern on the topic, stream); the camera is the topic's first name (``/camera/...`` -> ``camera``).
# Order matters: the first rule that matches wins.
DEFAULT_IMAGE_RULES: tuple[tuple[str, str], ...] = (
    (r"/aligned_depth_to_color/image_raw(/compressedDepth)?$", "depth"),  # RealSense, align_depth on
    (r"/depth/image_rect_raw(/compressedDepth)?$", "depth"),  # RealSense, unaligned depth
    (r"/depth/image(_raw)?(/compressedDepth)?$", "depth"),
    (r"/infra1/image_rect_raw(/compressed)?$", "left"),  # RealSense infrared stereo pair
    (r"/infra2/image_rect_raw(/compressed)?$", "right"),
    (r"/left/image_(rect_color|rect|raw|color)(/compressed)?$", "left"),  # stereo_image_proc
    (r"/right/image_(rect_color|rect|raw|color)(/compressed)?$", "right"),
    (r"/(color|rgb)/image_(raw|rect_raw|rect_color|rect)(/compressed)?$", "color"),
    (r"/thermal/image_raw(/compressed)?$", "thermal"),
    (r"/ir/image_raw(/compressed)?$", "ir"),
    (r"/image_(color|raw)(/compressed)?$", "color"),
)
# an unaligned depth topic is dropped when the aligned one is present (the pipelines want depth
# registered to colour)
_UNALIGNED_DEPTH = re.compile(r"/depth/image_rect_raw(/compressedDepth)?$")


def camera_info_topic(image_topic: str) -> str:
    """The sibling camera_info of an image topic (``/ns/image_raw[/compressed]`` -> ``/ns/camera_info``)."""
    base = re.sub(r"/(compressed|compressedDepth)$", "", image_topic)
    return base.rsplit("/", 1)[0] + "/camera_info"


def default_images(topics: dict[str, str]) -> list[ImageTopic]:
    """Image topics of a bag (topic -> message type) mapped by the default rules; the others are left."""
    found: list[ImageTopic] = []
    for topic, msgtype in sorted(topics.items()):
        if msgtype not in IMAGE_TYPES:
            continue
        for pattern, stream in DEFAULT_IMAGE_RULES:
            match = re.search(pattern, topic)
            if match:
                camera = topic.strip("/").split("/")[0] if topic[: match.start()].strip("/") else "camera"
                camera = re.sub(r"[^A-Za-z0-9_\-]", "_", camera)
                found.append(ImageTopic(topic=topic, camera=camera, stream=stream))
                break
    kept, seen = [], set()
    for image in found:
        aligned_exists = _UNALIGNED_DEPTH.search(image.topic) and any(
            "aligned_depth" in other.topic and other.camera == image.camera for other in found
        )
        if aligned_exists or (image.camera, image.stream) in seen:
            continue  # one topic per camera stream: raw before compressed (sorted), aligned depth first
        seen.add((image.camera, image.stream))
        kept.append(image)
    return kept


def default_series(topics: dict[str, str]) -> list[SeriesTopic]:
    out = []
    for topic, msgtype in sorted(topics.items()):
        if msgtype in SERIES_TYPES:
            out.append(
                SeriesTopic(topic=topic, name=re.sub(r"[^A-Za-z0-9_\-]", "_", topic.strip("/")) or "series")
            )
    return out
