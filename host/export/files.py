"""A run's products as plain files other tools open directly (``python -m host export RUN --files DIR``):

DIR/clouds/<name>.ply     every cloud, binary PLY, float64 x/y/z (CloudCompare, MeshLab, Open3D);
                          a cloud far from the origin also names its centre in a
                          ``comment offset X Y Z`` line, for tools that shift before using float32
DIR/meshes/<name>.ply     every mesh, PLY and GLB (Blender, three.js, Windows 3D viewer)
DIR/meshes/<name>.glb
DIR/traits/<name>.csv     every traits table, CSV and Parquet (typed columns; pandas, R arrow, DuckDB)
DIR/traits/<name>.parquet
DIR/colmap/<model>/       COLMAP models of turntable runs (cameras/images/points3D.txt; COLMAP GUI)
DIR/cameras.json          the run's cameras and views (form in docs/ecosystem.md)
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from agent.errors import StorageError
from host.export.products import Product, atomic_output, run_products, write_bytes_atomic
from host.runs import load_run, write_json_atomic

log = structlog.get_logger("phenorig.export")

LARGE_COORDINATE_M = 1e4
CAMERAS_FORMAT = "phenorig.cameras/1"


def write_ply_float64(path: Path, points: np.ndarray, colors: np.ndarray | None = None) -> Path:
    """Binary little-endian PLY with double x/y/z (and uchar red/green/blue); written atomically."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if not np.isfinite(points).all():
        raise StorageError(f"{path}: the cloud holds non-finite coordinates")
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    record = np.empty(len(points), dtype=np.dtype(fields))
    record["x"], record["y"], record["z"] = points.T
    if colors is not None:
        rgb = np.clip(np.asarray(colors)[:, :3], 0, 255).astype(np.uint8)
        record["red"], record["green"], record["blue"] = rgb.T
    header = ["ply", "format binary_little_endian 1.0", "comment written by phenorig host.export"]
    if len(points) and np.abs(points).max() > LARGE_COORDINATE_M:
        centre = np.round(points.mean(axis=0), 3)
        header.append("comment offset " + " ".join(f"{v:.3f}" for v in centre))
    header.append(f"element vertex {len(points)}")
    header += [f"property {'double' if t == '<f8' else 'uchar'} {n}" for n, t in fields]
    header.append("end_header")
    write_bytes_atomic(path, ("\n".join(header) + "\n").encode("ascii") + record.tobytes())
    return path


def write_mesh(folder: Path, product: Product) -> list[Path]:
    import trimesh

    mesh = trimesh.Trimesh(
        vertices=product.points, faces=product.faces, vertex_colors=product.colors, process=False
    )
    out = []
    for suffix in (".ply", ".glb"):
        target = folder / f"{product.path.stem}{suffix}"
        write_bytes_atomic(target, mesh.export(file_type=suffix[1:]))
        out.append(target)
    return out


def write_traits(folder: Path, product: Product) -> list[Path]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    csv_target = folder / f"{product.path.stem}.csv"
    write_bytes_atomic(csv_target, product.path.read_bytes())  # the table as the pipeline wrote it
    columns = list(product.rows[0]) if product.rows else []
    table = pa.table({c: _column(c, [row.get(c) for row in product.rows]) for c in columns})
    parquet_target = folder / f"{product.path.stem}.parquet"
    with atomic_output(parquet_target) as tmp:
        pq.write_table(table, tmp)
    return [csv_target, parquet_target]


def _column(name: str, values: list) -> Any:
    """A typed Arrow column: int64 or float64 when every cell is a number (None = null), else text."""
    import pyarrow as pa

    present = [v for v in values if v is not None]
    if present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        return pa.array(values, pa.int64())
    if present and all(isinstance(v, int | float) and not isinstance(v, bool) for v in present):
        return pa.array([None if v is None else float(v) for v in values], pa.float64())
    return pa.array([None if v is None else str(v) for v in values], pa.string())


def cameras_document(run_frames: list[dict], sfm_cameras: dict[str, Any]) -> dict[str, Any]:
    """The run's cameras (intrinsics per camera stream) and views (one per frame, posed)."""
    from host.sfm import turntable_cam_from_table

    cameras: dict[str, Any] = {}
    views = []
    for frame in sorted(run_frames, key=lambda f: (f["step"], f["camera"], f["stream"])):
        key = f"{frame['camera']}/{frame['stream']}"
        k = frame.get("intrinsics") or {}
        if "fx" in k and key not in cameras:
            cameras[key] = {
                "width": k.get("width", frame.get("width")),
                "height": k.get("height", frame.get("height")),
                "fx": k["fx"],
                "fy": k["fy"],
                "cx": k["cx"],
                "cy": k["cy"],
                "dist": list(k.get("dist") or []),
                "K": [[k["fx"], 0.0, k["cx"]], [0.0, k["fy"], k["cy"]], [0.0, 0.0, 1.0]],
            }
        view: dict[str, Any] = {
            "file": frame.get("file"),
            "camera": key,
            "step": frame["step"],
            "capture_ns": frame.get("capture_ns"),
            "pose": frame.get("pose") or {},
        }
        world_to_cam = (frame.get("camera_pose") or {}).get("world_to_cam")
        if world_to_cam is not None:
            m = np.asarray(world_to_cam, float)
            view["cam_from_world"] = m.tolist()
            view["centre_world_m"] = (-m[:3, :3].T @ m[:3, 3]).tolist()
            angle = (frame.get("pose") or {}).get("turntable_deg")
            if angle is not None:
                view["cam_from_table"] = turntable_cam_from_table(m, float(angle)).tolist()
        views.append(view)
    return {
        "format": CAMERAS_FORMAT,
        "units": "metres, pixels",
        "convention": "OpenCV camera axes (x right, y down, z forward); cam_from_X maps points of X into "
        "the camera; the table frame is the world at turntable angle 0, turning about +z",
        "cameras": cameras,
        "views": views,
        "sfm": sfm_cameras,
    }


def export_files(run_dir: str | Path, out_dir: str | Path) -> dict[str, Any]:
    run = load_run(run_dir)
    out = Path(out_dir)
    written: dict[str, list[str]] = {"clouds": [], "meshes": [], "traits": [], "colmap": []}
    for product in run_products(run.path, run.frames):
        if product.kind == "cloud":
            written["clouds"].append(
                str(
                    write_ply_float64(
                        out / "clouds" / f"{product.path.stem}.ply", product.points, product.colors
                    )
                )
            )
        elif product.kind == "mesh":
            written["meshes"] += [str(p) for p in write_mesh(out / "meshes", product)]
        elif product.kind == "traits":
            written["traits"] += [str(p) for p in write_traits(out / "traits", product)]
    sfm_cameras = {}
    for model in sorted(p for p in run.products.glob("*_colmap") if p.is_dir()):
        target = out / "colmap" / model.name
        shutil.copytree(model, target, dirs_exist_ok=True)
        written["colmap"].append(str(target))
    for cams in sorted(run.products.glob("*_cameras.json")):
        try:
            sfm_cameras[cams.stem] = json.loads(cams.read_text())
        except ValueError:
            log.error("SfM cameras file unreadable, left out of cameras.json", file=str(cams))
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "cameras.json", cameras_document(run.frames, sfm_cameras))
    written["cameras"] = [str(out / "cameras.json")]
    log.info("run exported to plain files", run=run.manifest.get("run_id"), folder=str(out))
    return written
