"""A recorded run -> a Rerun recording (``.rrd``): every camera posed in 3D with its pinhole and images on
the ``capture`` timeline (and ``step``), the turntable turning, the run's events as a text log, and
the products at rest: clouds, meshes, pictures, traits tables.

Entities: ``world/<camera>/<stream>`` (Transform3D world->camera, Pinhole, Image or DepthImage),
``world/turntable`` (rotation about +z), ``world/turntable/<cloud|mesh>/<name>``, ``events``,
``products/picture/<name>``, ``traits/<name>`` (markdown table, and each numeric column as values)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import structlog

from agent.errors import StorageError
from host.export.products import Product, atomic_output, exportable_run, run_events, run_products
from host.runs import RecordedRun

log = structlog.get_logger("phenorig.export")

LARGE_COORDINATE_M = 1e4  # beyond this float32 positions lose millimetres: log them about an offset
FLUSH_TIMEOUT_S = 120.0  # a viewer that stopped reading must not hang the export


def export_rerun(run_dir: str | Path, target: str | Path) -> dict[str, Any]:
    """Write the run to a ``.rrd`` file (atomically)."""
    import rerun as rr

    run = exportable_run(run_dir)
    rec = rr.RecordingStream("phenorig", recording_id=_run_id(run))
    target = Path(target)
    with atomic_output(target, ".tmp.rrd") as tmp:
        rec.save(str(tmp))
        counts = _log_run(rec, run)
        rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        rec.disconnect()
    log.info("run exported to Rerun", run=_run_id(run), path=str(target))
    return {"rrd": str(target), "entities": dict(sorted(counts.items()))}


def send_to_viewer(run_dir: str | Path, url: str) -> dict[str, Any]:
    """Stream the run to a running Rerun viewer or server (``rerun+http://host:9876/proxy``)."""
    import rerun as rr

    run = exportable_run(run_dir)
    _check_listening(url)
    rec = rr.RecordingStream("phenorig", recording_id=_run_id(run))
    try:
        rec.connect_grpc(url)
        counts = _log_run(rec, run)
        rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
    except Exception as exc:  # rerun raises its own types for a refused or dead connection
        raise StorageError(f"Rerun viewer at {url}: {exc}") from None
    finally:
        rec.disconnect()
    log.info("run sent to a Rerun viewer", run=_run_id(run), url=url)
    return {"url": url, "entities": dict(sorted(counts.items()))}


def _check_listening(url: str, timeout_s: float = 3.0) -> None:
    """Fail fast, in one line, when nothing listens at the URL (rerun would retry, then drop)."""
    import socket
    from urllib.parse import urlparse

    parsed = urlparse(url)
    host, port = parsed.hostname or "127.0.0.1", parsed.port or 9876
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as exc:
        raise StorageError(f"no Rerun viewer listening at {url} ({exc})") from None


def _run_id(run: RecordedRun) -> str:
    return str(run.manifest.get("run_id") or run.path.name)


def _log_run(rec: Any, run: RecordedRun) -> dict[str, int]:
    import rerun as rr

    counts: dict[str, int] = {}
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    _log_frames(rec, run, counts)
    _log_events(rec, run)
    poses = _camera_poses(run)
    for product in run_products(run.path, run.frames):
        _log_product(rec, product, counts, poses)
    return counts


def _at(rec: Any, frame: dict) -> None:
    rec.set_time("capture", timestamp=np.datetime64(int(frame.get("capture_ns") or 0), "ns"))
    rec.set_time("step", sequence=int(frame.get("step", 0)))


def _log_frames(rec: Any, run: RecordedRun, counts: dict[str, int]) -> None:
    import rerun as rr
    from tqdm import tqdm

    turned_at = None
    for frame in tqdm(run.frames_of(), desc="Rerun frames", unit="frame"):
        _at(rec, frame)
        entity = f"world/{frame['camera']}/{frame['stream']}"
        world_to_cam = (frame.get("camera_pose") or {}).get("world_to_cam")
        if world_to_cam is not None:
            m = np.asarray(world_to_cam, float)
            rec.log(
                entity,
                rr.Transform3D(
                    translation=m[:3, 3], mat3x3=m[:3, :3], relation=rr.TransformRelation.ChildFromParent
                ),
            )
        k = frame.get("intrinsics") or {}
        if "fx" in k:
            matrix = [[k["fx"], 0, k["cx"]], [0, k["fy"], k["cy"]], [0, 0, 1]]
            rec.log(
                entity,
                rr.Pinhole(
                    image_from_camera=matrix,
                    resolution=[k["width"], k["height"]],
                    camera_xyz=rr.ViewCoordinates.RDF,
                ),
            )
        image = run.image(frame)
        if frame["stream"] == "depth":
            rec.log(f"{entity}/image", rr.DepthImage(image, meter=1000.0))
        else:
            rec.log(f"{entity}/image", rr.Image(image))
        pose = frame.get("pose") or {}
        if "turntable_deg" in pose and frame["step"] != turned_at:
            turned_at = frame["step"]
            turn = rr.RotationAxisAngle(axis=[0, 0, 1], degrees=float(pose["turntable_deg"]))
            rec.log("world/turntable", rr.Transform3D(rotation=turn))
        counts[entity] = counts.get(entity, 0) + 1


def _log_events(rec: Any, run: RecordedRun) -> None:
    import rerun as rr

    levels = {"info": rr.TextLogLevel.INFO, "warn": rr.TextLogLevel.WARN, "error": rr.TextLogLevel.ERROR}
    for t_ns, level, text in run_events(run):
        rec.set_time("capture", timestamp=np.datetime64(t_ns, "ns"))
        rec.log("events", rr.TextLog(text, level=levels[level]))


def _camera_poses(run: RecordedRun) -> dict[tuple[str, str], np.ndarray]:
    out = {}
    for frame in run.frames:
        world_to_cam = (frame.get("camera_pose") or {}).get("world_to_cam")
        if world_to_cam is not None:
            out.setdefault((frame["camera"], frame["stream"]), np.asarray(world_to_cam, float))
    return out


def _log_product(rec: Any, product: Product, counts: dict[str, int], poses: dict) -> None:
    """Stereo clouds are brought from their left eye into the world (when the eye is posed); turntable
    models ride on the turntable."""
    import rerun as rr

    name = product.topic_name
    if product.kind in ("cloud", "mesh"):
        entity = f"world/turntable/{product.kind}/{name}"
        coordinates = np.asarray(product.points, float)
        if product.camera is not None:
            entity = f"world/{product.kind}/{name}"
            world_to_cam = poses.get(product.camera)
            if world_to_cam is not None:
                cam_to_world = np.linalg.inv(world_to_cam)
                coordinates = coordinates @ cam_to_world[:3, :3].T + cam_to_world[:3, 3]
        points, offset = _about_offset(coordinates)
        if offset is not None:
            rec.log(entity, rr.Transform3D(translation=offset), static=True)
        if product.kind == "cloud":
            rec.log(entity, rr.Points3D(points, colors=product.colors), static=True)
        else:
            rec.log(
                entity,
                rr.Mesh3D(
                    vertex_positions=points, triangle_indices=product.faces, vertex_colors=product.colors
                ),
                static=True,
            )
    elif product.kind == "picture":
        entity = f"products/picture/{name}"
        rec.log(
            entity, rr.EncodedImage(contents=product.path.read_bytes(), media_type="image/png"), static=True
        )
    elif product.kind == "traits":
        entity = f"traits/{name}"
        rec.log(
            entity, rr.TextDocument(_markdown(product.rows), media_type=rr.MediaType.MARKDOWN), static=True
        )
        numeric = _numeric_columns(product.rows)
        if numeric:
            rec.log(f"{entity}/values", rr.AnyValues(**numeric), static=True)
    else:
        return
    counts[entity] = counts.get(entity, 0) + 1


def _about_offset(points: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Float32 positions keep ~0.1 mm only within a few km: far clouds are logged about their centre."""
    points = np.asarray(points, float)
    if len(points) and np.abs(points).max() > LARGE_COORDINATE_M:
        offset = np.round(points.mean(axis=0))
        return (points - offset).astype(np.float32), offset
    return points.astype(np.float32), None


def _markdown(rows: list[dict]) -> str:
    if not rows:
        return "(no rows)"
    columns = list(rows[0])
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        lines.append("| " + " | ".join("" if row.get(c) is None else str(row.get(c)) for c in columns) + " |")
    return "\n".join(lines)


def _numeric_columns(rows: list[dict]) -> dict[str, np.ndarray]:
    out = {}
    for column in rows[0] if rows else []:
        values = [row.get(column) for row in rows]
        if all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
            out[column] = np.asarray(values, float)
    return out
