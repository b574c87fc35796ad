"""A ROS bag or MCAP file -> a recorded run, written by the recorder's own RunWriter (same layout,
same checks): images grouped into frame sets by timestamp (one step each, skew recorded), intrinsics
from camera_info, camera poses from tf, turntable/gantry/odometry poses from joint states and
odometry, IMU and the like kept as ``series/<name>.jsonl``."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from agent import codec
from agent.errors import StorageError
from host.bags.mapping import (
    IMAGE_TYPES,
    BagMapping,
    ImageTopic,
    SeriesTopic,
    camera_info_topic,
    default_images,
    default_series,
)
from host.bags.quality import import_quality, save_sync_picture
from host.bags.reader import image_array, intrinsics_of, open_bag, stamp_ns
from host.bags.series import PoseTrack, SeriesFiles, series_line
from host.bags.tf import TfTree
from host.recorder import RunWriter
from host.runs import file_safe

log = structlog.get_logger("phenorig.bags")

SIDECAR_FRAMES = "/phenorig/frames"  # PhenoRig's own export: each frame's metadata as JSON
SIDECAR_MANIFEST = "/phenorig/manifest"


@dataclass
class ImageRecord:
    topic: str
    ordinal: int  # n-th message of its topic: the same in both passes over the bag
    t_ns: int
    frame_id: str
    image: ImageTopic
    step: int = -1
    skew_ns: int = 0


@dataclass
class Scan:
    images: list[ImageRecord] = field(default_factory=list)
    infos: dict[str, dict[str, Any]] = field(default_factory=dict)
    tf: TfTree = field(default_factory=TfTree)
    poses: PoseTrack = field(default_factory=PoseTrack)
    series: SeriesFiles | None = None
    sidecar: dict[tuple[str, int], dict[str, Any]] = field(default_factory=dict)
    manifest: dict[str, Any] | None = None
    unused: list[str] = field(default_factory=list)  # topics of the bag nothing maps
    steps: int = 0  # frame sets, once grouped


def import_bag(
    bag: str | Path, out: str | Path, mapping: BagMapping | None = None, run_id: str | None = None
) -> dict[str, Any]:
    """Import ``bag`` into ``out/<rig>/<run_id>``; returns a summary. Refuses (StorageError, nothing
    written) a bag without mapped images and a run folder that exists already."""
    bag, out, mapping = Path(bag), Path(out), mapping or BagMapping()
    with open_bag(bag) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        images = _mapped_images(mapping, topics, bag)
        series = mapping.series if mapping.series is not None else default_series(topics)
        for item in series:
            if item.topic not in topics:
                raise StorageError(f"{bag}: mapped series topic {item.topic} is not in the bag")
        scan = Scan(series=SeriesFiles(out))
        try:
            _scan(reader, images, series, mapping, scan)
            if not scan.images:
                raise StorageError(f"{bag}: the image topics {[i.topic for i in images]} hold no messages")
            sets = assign_frame_sets(scan.images, int(mapping.sync_tolerance_s * 1e9))
            scan.steps = len(sets)
            original = scan.manifest or {}
            run_id = file_safe(run_id or original.get("run_id") or bag.stem.split(".")[0])
            rig = file_safe(original.get("rig") or mapping.rig) if mapping.rig == "imported" else mapping.rig
            if (out / rig / run_id).exists():
                raise StorageError(
                    f"{out / rig / run_id} exists already: import into another --out or pass --run-id"
                )
            writer = RunWriter(out, rig, run_id)
            uncalibrated = _uncalibrated(images, scan)
            stored = _fill_run(reader, writer, bag, mapping, scan, sets, original, len(topics), uncalibrated)
        finally:
            scan.series.discard()  # moved into the run by then, or thrown away with it
    skews = [abs(r.skew_ns) for r in scan.images]
    if scan.unused:
        log.warning("bag topics left out (no mapping for them)", run=run_id, topics=scan.unused)
    log.info("bag imported", run=run_id, bag=str(bag), frames=stored, steps=len(sets))
    return {
        "run": str(writer.path),
        "frames": stored,
        "steps": len(sets),
        "streams": sorted({f"{i.camera}/{i.stream}" for i in images}),
        "max_skew_ms": round(max(skews) / 1e6, 3),
        "series": sorted(scan.series.counts),
        "status": writer.manifest.get("status"),
        "unused_topics": scan.unused,
        "trustworthy": writer.manifest["import_quality"]["trustworthy"],
        "without_camera_info": uncalibrated,
    }


def _fill_run(
    reader: Any,
    writer: RunWriter,
    bag: Path,
    mapping: BagMapping,
    scan: Scan,
    sets: list,
    original: dict,
    n_topics: int,
    uncalibrated: list[str],
) -> int:
    """Plan, frames, series, checks and picture of a new run; a failure half way removes the run
    (bad input changes nothing). Returns the frames stored."""
    done = False
    try:
        info = _plan_info(bag, mapping, scan, sets, original)
        writer.manifest["sync"] = _sync_summary(mapping, info["steps"])
        writer.manifest["imported_from"] = {"path": str(bag), "topics": n_topics, "unused": scan.unused}
        writer.set_plan(info)
        stored, posed = _write_frames(reader, writer, scan, mapping, bag, writer.run_id, writer.rig)
        scan.series.move_into(writer.path)
        writer.manifest["import_quality"] = import_quality(info["steps"], uncalibrated, posed, stored)
        save_sync_picture(writer.path / "products" / "import_sync.png", scan.images, sets)
        writer.set_agent_state("completed", {"time_ns": max(r.t_ns for r in scan.images)})
        done = True
    finally:
        writer.close()
        if done:
            writer.save()
        else:
            shutil.rmtree(writer.path, ignore_errors=True)
    return stored


def _uncalibrated(images: list[ImageTopic], scan: Scan) -> list[str]:
    missing = [i.topic for i in images if (i.camera_info or camera_info_topic(i.topic)) not in scan.infos]
    if missing:
        log.warning("image topics without camera_info: their frames have no intrinsics", topics=missing)
    return missing


def _mapped_images(mapping: BagMapping, topics: dict[str, str], bag: Path) -> list[ImageTopic]:
    images = list(mapping.images) or default_images(topics)
    seen: dict[tuple[str, str], str] = {}
    for image in images:
        other = seen.setdefault((image.camera, image.stream), image.topic)
        if other != image.topic:
            raise StorageError(f"{bag}: {other} and {image.topic} both map to {image.camera}/{image.stream}")
    for image in images:
        if image.topic not in topics:
            raise StorageError(f"{bag}: mapped topic {image.topic} is not in the bag")
        if topics[image.topic] not in IMAGE_TYPES:
            raise StorageError(f"{bag}: {image.topic} is a {topics[image.topic]}, not an image")
    if not images:
        listing = ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"
        raise StorageError(f"{bag}: no image topic matches the mapping; topics: {listing}")
    return images


def _scan(
    reader: Any, images: list[ImageTopic], series: list[SeriesTopic], mapping: BagMapping, scan: Scan
) -> None:
    """First pass: everything but the pixels."""
    by_topic = {i.topic: i for i in images}
    info_topics = {(i.camera_info or camera_info_topic(i.topic)): i for i in images}
    series_names = {s.topic: s.name for s in series}
    wanted = set(by_topic) | set(info_topics) | set(series_names)
    wanted |= {SIDECAR_FRAMES, SIDECAR_MANIFEST, mapping.poses.odometry_topic or ""}
    pose_types = ("sensor_msgs/msg/JointState", "tf2_msgs/msg/TFMessage")
    wanted |= {c.topic for c in reader.connections if c.msgtype in pose_types}
    scan.unused = sorted({c.topic for c in reader.connections} - wanted)
    connections = [c for c in reader.connections if c.topic in wanted]
    ordinals: dict[str, int] = {}
    for conn, log_ns, raw in reader.messages(connections=connections):
        topic, msgtype = conn.topic, conn.msgtype
        if topic in by_topic:
            msg = reader.deserialize(raw, msgtype)
            n = ordinals[topic] = ordinals.get(topic, -1) + 1
            t_ns = stamp_ns(msg) or int(log_ns)  # a driver without stamps: the time it was logged
            scan.images.append(ImageRecord(topic, n, t_ns, str(msg.header.frame_id), by_topic[topic]))
            continue
        msg = reader.deserialize(raw, msgtype)
        if topic in info_topics and msgtype == "sensor_msgs/msg/CameraInfo":
            scan.infos.setdefault(topic, intrinsics_of(msg))
        elif msgtype == "tf2_msgs/msg/TFMessage":
            scan.tf.add(msg, static=topic.endswith("tf_static"))
        elif topic in (SIDECAR_FRAMES, SIDECAR_MANIFEST) and msgtype == "std_msgs/msg/String":
            _read_sidecar(scan, topic, str(msg.data))
        if msgtype == "sensor_msgs/msg/JointState":
            scan.poses.add_joints(msg, int(log_ns), mapping.poses)
        elif msgtype == "nav_msgs/msg/Odometry" and topic == mapping.poses.odometry_topic:
            scan.poses.add_odometry(msg)
        if topic in series_names:
            line = series_line(msg, msgtype, int(log_ns))
            if line is not None:
                scan.series.write(series_names[topic], line)


def _read_sidecar(scan: Scan, topic: str, text: str) -> None:
    try:
        data = json.loads(text)
    except ValueError:
        log.warning("unreadable PhenoRig metadata message ignored", topic=topic)
        return
    if topic == SIDECAR_MANIFEST and isinstance(data, dict):
        scan.manifest = data
    elif isinstance(data, dict) and "ros_topic" in data and "capture_ns" in data:
        scan.sidecar[(data["ros_topic"], int(data["capture_ns"]))] = data


def assign_frame_sets(records: list[ImageRecord], tolerance_ns: int) -> list[list[ImageRecord]]:
    """Group images into frame sets: a set takes each camera stream at most once, within
    ``tolerance_ns`` of its first image; each image's skew from the set's reference (the median
    stamp) is recorded. Sets are the run's steps, in time order."""
    sets: list[list[ImageRecord]] = []
    current: list[ImageRecord] = []
    for record in sorted(records, key=lambda r: (r.t_ns, r.topic)):
        key = (record.image.camera, record.image.stream)
        if current and (
            record.t_ns - current[0].t_ns > tolerance_ns
            or key in {(r.image.camera, r.image.stream) for r in current}
        ):
            sets.append(current)
            current = []
        current.append(record)
    if current:
        sets.append(current)
    for step, members in enumerate(sets):
        stamps = sorted(r.t_ns for r in members)
        reference = stamps[(len(stamps) - 1) // 2]  # the (lower) median: exact integer nanoseconds
        for record in members:
            record.step, record.skew_ns = step, record.t_ns - reference
    return sets


def _plan_info(bag: Path, mapping: BagMapping, scan: Scan, sets: list, original: dict) -> dict[str, Any]:
    streams = sorted({(r.image.camera, r.image.stream) for r in scan.images})
    steps = []
    for index, members in enumerate(sets):
        have = {(r.image.camera, r.image.stream) for r in members}
        steps.append(
            {
                "index": index,
                "motion": None,
                "settle_s": 0.0,
                "cameras": sorted({r.image.camera for r in members}),
                "strobe": None,
                "label": "frame set",
                "reference_ns": members[0].t_ns - members[0].skew_ns,
                "skew_ms": round(max(abs(r.skew_ns) for r in members) / 1e6, 3),
                "missing": [f"{c}/{s}" for c, s in streams if (c, s) not in have],
            }
        )
    plan = dict(original.get("plan") or {"kind": mapping.plan_kind or "imported"})
    if mapping.plan_kind:
        plan["kind"] = mapping.plan_kind
    return {
        "plan_name": original.get("plan_name") or "imported",
        "plan": plan,
        "steps": steps,
        "expected_frames": len(scan.images),
        "config_digest": original.get("config_digest"),
        "config_source": str(bag),
    }


def _sync_summary(mapping: BagMapping, steps: list[dict]) -> dict[str, Any]:
    return {
        "tolerance_s": mapping.sync_tolerance_s,
        "frame_sets": len(steps),
        "incomplete_sets": sum(1 for s in steps if s["missing"]),
        "max_skew_ms": max(s["skew_ms"] for s in steps),
    }


def _write_frames(
    reader: Any, writer: RunWriter, scan: Scan, mapping: BagMapping, bag: Path, run_id: str, rig: str
) -> tuple[int, int]:
    """Second pass: the pixels. Returns the frames stored and how many of them have a camera pose."""
    from tqdm import tqdm

    records = {(r.topic, r.ordinal): r for r in scan.images}
    topics = {r.topic for r in scan.images}
    connections = [c for c in reader.connections if c.topic in topics]
    ordinals: dict[str, int] = {}
    tolerance_ns = max(int(mapping.sync_tolerance_s * 1e9), 50_000_000)
    stored = posed = 0
    with tqdm(total=len(records), desc="importing frames", unit="frame") as bar:
        for sequence, (conn, log_ns, raw) in enumerate(reader.messages(connections=connections)):
            n = ordinals[conn.topic] = ordinals.get(conn.topic, -1) + 1
            record = records[(conn.topic, n)]
            msg = reader.deserialize(raw, conn.msgtype)
            try:
                image = image_array(msg, conn.msgtype, record.image.stream, record.image.depth_unit_m)
            except StorageError as exc:
                raise StorageError(f"{bag}: {conn.topic} message {n}: {exc}") from None
            meta = _frame_meta(record, image, scan, mapping, run_id, rig, sequence, tolerance_ns)
            meta["publish_ns"] = int(log_ns)
            encoding = codec.choose_encoding(image, "png")
            payload = codec.encode(image, encoding)
            meta |= {"encoding": encoding, "checksum": codec.checksum(payload)}
            stored += writer.store(meta, payload)
            posed += "camera_pose" in meta
            bar.update(1)
    return stored, posed


def _frame_meta(
    record: ImageRecord,
    image: np.ndarray,
    scan: Scan,
    mapping: BagMapping,
    run_id: str,
    rig: str,
    sequence: int,
    tolerance_ns: int,
) -> dict[str, Any]:
    cam, stream = record.image.camera, record.image.stream
    base = dict(scan.sidecar.get((record.topic, record.t_ns), {}))
    base.pop("ros_topic", None)
    intrinsics = _intrinsics_for(record, scan, image.shape)
    meta = base | {
        "version": 1,
        "frame_id": f"{run_id}:{record.step}:{cam}:{stream}",
        "rig": rig,
        "run_id": run_id,
        "plan": base.get("plan", "imported"),
        "step": record.step,
        "steps": scan.steps,
        "expected_frames": len(scan.images),
        "camera": cam,
        "stream": stream,
        "sequence": sequence,
        "device_sequence": record.ordinal,
        "trigger_id": f"{run_id}:{record.step}",
        "capture_ns": record.t_ns,
        "device_ts_ns": record.t_ns,
        "width": int(image.shape[1]),
        "height": int(image.shape[0]),
        "channels": 1 if image.ndim == 2 else int(image.shape[2]),
        "dtype": str(image.dtype),
        "shape": list(image.shape),
        "channel_order": "rgb" if image.ndim == 3 else None,
        "units": {"depth": "mm", "thermal": "degC"}.get(stream),
        "sync": {"skew_ns": record.skew_ns, "tolerance_s": mapping.sync_tolerance_s},
        "source": {"topic": record.topic, "ros_frame_id": record.frame_id, "message": record.ordinal},
    }
    meta["intrinsics"] = intrinsics or base.get("intrinsics")
    if stream in ("left", "right"):
        stereo = _stereo_of(record, scan)
        if stereo:
            meta["stereo"] = (base.get("stereo") or {}) | stereo
    pose = scan.poses.at(record.t_ns, tolerance_ns)
    meta["pose"] = (base.get("pose") or {}) | pose
    world_to_cam = _camera_pose(record, scan, mapping, tolerance_ns)
    if world_to_cam is not None:
        meta["camera_pose"] = (base.get("camera_pose") or {}) | {"world_to_cam": world_to_cam}
    return meta


def _intrinsics_for(record: ImageRecord, scan: Scan, shape: tuple) -> dict[str, Any] | None:
    """The camera_info of the image's topic, if it describes images of this size (a driver that
    changed resolution mid-bag must not lend one size's focal length to another)."""
    topic = record.image.camera_info or camera_info_topic(record.topic)
    found = scan.infos.get(topic)
    if found is None:
        return None
    if (found["height"], found["width"]) != tuple(shape[:2]) and found["width"] > 0:
        log.warning(
            "camera_info is for another image size: frame left without intrinsics",
            topic=record.topic,
            step=record.step,
            info=f"{found['width']}x{found['height']}",
            image=f"{shape[1]}x{shape[0]}",
        )
        return None
    return {k: v for k, v in found.items() if k not in ("baseline_m", "projection_tx")}


def _stereo_of(record: ImageRecord, scan: Scan) -> dict[str, Any] | None:
    """A stereo pair's baseline from the right eye's camera_info of the same camera (ROS: P[3])."""
    cam = record.image.camera
    rights = {r.topic: r.image for r in scan.images if r.image.camera == cam and r.image.stream == "right"}
    for other in rights.values():
        info = scan.infos.get(other.camera_info or camera_info_topic(other.topic))
        if info and "baseline_m" in info:
            rectified = "rect" in record.topic or not any(abs(c) > 1e-12 for c in info["dist"])
            return {"baseline_m": info["baseline_m"], "rectified": rectified}
    return None


def _camera_pose(record: ImageRecord, scan: Scan, mapping: BagMapping, tolerance_ns: int) -> list | None:
    frame = record.frame_id.strip("/")
    if not frame or frame not in scan.tf.parent:
        return None
    world = mapping.world_frame or scan.tf.root_of(frame)
    world_T_cam = scan.tf.lookup(world, frame, record.t_ns, tolerance_ns)
    if world_T_cam is None:
        return None
    return np.linalg.inv(world_T_cam).tolist()
