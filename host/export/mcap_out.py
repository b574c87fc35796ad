"""A recorded run -> one MCAP file of ROS 2 messages (profile ``ros2``, CDR), which Foxglove opens as
it is and ``python -m host import`` reads back into the same run.

Topics: ``/<camera>/<stream>/image_raw`` (sensor_msgs/Image) and ``.../camera_info`` per frame; ``/tf_static``
(world -> each camera's optical frame, from ``camera_pose.world_to_cam``) and ``/tf`` (world ->
turntable, turning); ``/joint_states`` (turntable rad, gantry_x/y/z m); ``/phenorig/events``
(rcl_interfaces/Log); ``/phenorig/manifest`` and ``/phenorig/frames`` (std_msgs/String JSON: the run's
manifest and each frame's full metadata); products: ``/phenorig/cloud/<name>`` (PointCloud2),
``/phenorig/mesh/<name>`` (Marker TRIANGLE_LIST), ``/phenorig/traits/<name>`` (String JSON rows),
``/phenorig/summary/<name>`` (String JSON), ``/phenorig/picture/<name>`` (CompressedImage PNG)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from host.export import ros_messages as ros
from host.export.products import Product, atomic_output, exportable_run, run_events, run_products
from host.runs import RecordedRun

log = structlog.get_logger("phenorig.export")

WORLD = "world"
LARGE_COORDINATE_M = 1e4


def optical_frame(camera: str, stream: str) -> str:
    return f"{camera}_{stream}_optical_frame"


class _Channels:
    """One MCAP channel per topic, one schema per message type."""

    def __init__(self, writer: Any):
        self.writer = writer
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def write(self, topic: str, t_ns: int, msg: Any) -> None:
        msgtype = msg.__msgtype__
        if msgtype not in self.schemas:
            self.schemas[msgtype] = self.writer.register_schema(
                name=msgtype, encoding="ros2msg", data=ros.msgdef(msgtype).encode()
            )
        if topic not in self.channels:
            self.channels[topic] = self.writer.register_channel(
                topic=topic, message_encoding="cdr", schema_id=self.schemas[msgtype]
            )
        n = self.counts[topic] = self.counts.get(topic, 0) + 1
        self.writer.add_message(
            self.channels[topic],
            log_time=int(t_ns),
            data=ros.serialize(msg),
            publish_time=int(t_ns),
            sequence=n,
        )


def export_mcap(run_dir: str | Path, target: str | Path) -> dict[str, Any]:
    """Write the run to ``target`` (atomically); returns the topics and their message counts."""
    from mcap.writer import CompressionType, Writer

    run = exportable_run(run_dir)
    frames = sorted(run.frames, key=lambda f: (int(f.get("capture_ns") or 0), f["camera"], f["stream"]))
    t0 = int(frames[0].get("capture_ns") or 0)
    t_end = max(int(f.get("capture_ns") or 0) for f in frames)
    target = Path(target)
    with atomic_output(target) as tmp, open(tmp, "wb") as fh:
        writer = Writer(fh, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="phenorig host.export")
        channels = _Channels(writer)
        channels.write("/phenorig/manifest", t0, ros.string(json.dumps(run.manifest, default=str)))
        _write_static_tf(channels, frames, t0)
        _write_events(channels, run)
        _write_frames(channels, run, frames)
        turning = any("turntable_deg" in (f.get("pose") or {}) for f in frames)
        for product in run_products(run.path, frames):
            _write_product(channels, product, t_end, turning)
        writer.add_metadata("phenorig.manifest", {"manifest": json.dumps(run.manifest, default=str)})
        writer.finish()
        fh.flush()
        os.fsync(fh.fileno())
    log.info(
        "run exported to MCAP", run=run.manifest.get("run_id"), path=str(target), topics=len(channels.counts)
    )
    return {"mcap": str(target), "topics": dict(sorted(channels.counts.items()))}


def _write_static_tf(channels: _Channels, frames: list[dict], t0: int) -> None:
    poses: dict[str, list] = {}
    for f in frames:
        world_to_cam = (f.get("camera_pose") or {}).get("world_to_cam")
        if world_to_cam is not None:
            poses.setdefault(optical_frame(f["camera"], f["stream"]), world_to_cam)
    transforms = [
        ros.transform_stamped(t0, WORLD, child, np.linalg.inv(np.asarray(m, float)))
        for child, m in sorted(poses.items())
    ]
    if transforms:
        channels.write("/tf_static", t0, ros.tf_message(transforms))


def _write_events(channels: _Channels, run: RecordedRun) -> None:
    for t_ns, level, text in run_events(run):
        channels.write("/phenorig/events", t_ns, ros.log_message(t_ns, level, "phenorig.run", text))


def _write_frames(channels: _Channels, run: RecordedRun, frames: list[dict]) -> None:
    from tqdm import tqdm

    baselines = _baselines(frames)
    last_pose = None
    for f in tqdm(frames, desc="MCAP frames", unit="frame"):
        t_ns = int(f.get("capture_ns") or 0)
        cam, stream = f["camera"], f["stream"]
        base, frame_id = f"/{cam}/{stream}", optical_frame(cam, stream)
        image = run.image(f)
        channels.write(f"{base}/image_raw", t_ns, ros.image(t_ns, frame_id, image, depth=stream == "depth"))
        if f.get("intrinsics") and "fx" in f["intrinsics"]:
            tx = baselines.get((cam, f.get("trigger_id")), 0.0) if stream == "right" else 0.0
            channels.write(f"{base}/camera_info", t_ns, ros.camera_info(t_ns, frame_id, f["intrinsics"], tx))
        pose_key = (f.get("step"), json.dumps(f.get("pose") or {}, sort_keys=True))
        if pose_key != last_pose:  # once per step: every frame of a step shares the rig's pose
            _write_pose(channels, t_ns, f.get("pose") or {})
            last_pose = pose_key
        sidecar = {k: v for k, v in f.items() if k not in ("file", "received_ns")} | {
            "ros_topic": f"{base}/image_raw"
        }
        channels.write("/phenorig/frames", t_ns, ros.string(json.dumps(sidecar, default=str)))


def _write_pose(channels: _Channels, t_ns: int, pose: dict) -> None:
    """The turntable as a turning tf frame and a joint (rad); gantry axes as joints (m)."""
    joints = {}
    if "turntable_deg" in pose:
        joints["turntable"] = float(np.radians(pose["turntable_deg"]))
        turn = np.eye(4)
        turn[:3, :3] = _rot_z(joints["turntable"])
        channels.write("/tf", t_ns, ros.tf_message([ros.transform_stamped(t_ns, WORLD, "turntable", turn)]))
    for key, joint in (("x_mm", "gantry_x"), ("y_mm", "gantry_y"), ("z_mm", "gantry_z")):
        if key in pose:
            joints[joint] = float(pose[key]) / 1000.0
    if joints:
        channels.write("/joint_states", t_ns, ros.joint_state(t_ns, joints))


def _baselines(frames: list[dict]) -> dict[tuple, float]:
    out = {}
    for f in frames:
        stereo = f.get("stereo") or (f.get("intrinsics") or {}).get("stereo") or {}
        if f["stream"] in ("left", "right") and "baseline_m" in stereo:
            out[(f["camera"], f.get("trigger_id"))] = float(stereo["baseline_m"])
    return out


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _write_product(channels: _Channels, product: Product, t_ns: int, turning: bool) -> None:
    """Clouds and meshes in their frame: a stereo cloud in its left eye's optical frame, a turntable
    model on the turntable (at angle 0 the turntable frame is the world)."""
    name = product.topic_name
    frame = optical_frame(*product.camera) if product.camera else ("turntable" if turning else WORLD)
    points = None if product.points is None else np.asarray(product.points, float)
    if points is not None and len(points) and np.abs(points).max() > LARGE_COORDINATE_M:
        # float32 fields keep ~1 mm only within ~10 km: far geometry goes about its centre, in a frame
        # placed there (tf keeps the float64 offset)
        offset = np.eye(4)
        offset[:3, 3] = np.round(points.mean(axis=0))
        points = points - offset[:3, 3]
        child = f"{name}_origin"
        channels.write(
            "/tf_static", t_ns, ros.tf_message([ros.transform_stamped(t_ns, frame, child, offset)])
        )
        frame = child
    if product.kind == "cloud":
        channels.write(f"/phenorig/cloud/{name}", t_ns, ros.point_cloud(t_ns, frame, points, product.colors))
    elif product.kind == "mesh":
        channels.write(
            f"/phenorig/mesh/{name}",
            t_ns,
            ros.mesh_marker(t_ns, frame, name, points, product.faces, product.colors),
        )
    elif product.kind == "traits":
        channels.write(
            f"/phenorig/traits/{name}",
            t_ns,
            ros.string(json.dumps({"file": product.path.name, "rows": product.rows})),
        )
    elif product.kind == "summary":
        channels.write(
            f"/phenorig/summary/{name}", t_ns, ros.string(product.path.read_text(encoding="utf-8"))
        )
    elif product.kind == "picture":
        msg = ros.compressed_png(t_ns, f"picture_{name}", product.path.read_bytes())
        channels.write(f"/phenorig/picture/{name}", t_ns, msg)
