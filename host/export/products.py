"""The products of a run (``products/``) as typed items the exporters share: clouds and meshes (PLY, GLB,
OBJ), traits tables (CSV), summaries (JSON) and pictures (PNG)."""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from agent.errors import StorageError
from agent.fsutil import atomic_write
from host.runs import RecordedRun, load_run

log = structlog.get_logger("phenorig.export")


@dataclass
class Product:
    kind: str  # cloud, mesh, traits, summary, picture
    path: Path
    points: np.ndarray | None = None  # cloud points / mesh vertices (N, 3) float64
    colors: np.ndarray | None = None  # (N, 3) uint8
    faces: np.ndarray | None = None  # (F, 3) int
    rows: list[dict[str, Any]] = field(default_factory=list)
    camera: tuple[str, str] | None = None  # (camera, stream) whose frame the coordinates are in

    @property
    def topic_name(self) -> str:
        return re.sub(r"[^A-Za-z0-9_]", "_", self.path.stem)


def _ply_faces(path: Path) -> int:
    """Faces a PLY header declares (0 for a point cloud)."""
    with open(path, "rb") as fh:
        head = fh.read(4096).split(b"end_header", 1)[0].decode("ascii", errors="replace")
    match = re.search(r"^element face (\d+)", head, re.MULTILINE)
    return int(match.group(1)) if match else 0


def load_mesh(path: Path) -> Product:
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for a bad file
        raise StorageError(f"{path}: cannot read the mesh ({exc})") from None
    colors = None
    visual = getattr(mesh, "visual", None)
    if visual is not None and getattr(visual, "kind", None) == "vertex":
        colors = np.asarray(visual.vertex_colors)[:, :3].astype(np.uint8)
    return Product("mesh", path, np.asarray(mesh.vertices, float), colors, np.asarray(mesh.faces, int))


def load_cloud(path: Path) -> Product:
    from host.cloud import read_ply

    cloud = read_ply(path)
    return Product("cloud", path, np.asarray(cloud.points, float), cloud.colors)


def _value(text: str) -> Any:
    """CSV cells as numbers where they are numbers (finite), else text; empty -> None."""
    if text == "":
        return None
    try:
        number = float(text)
    except ValueError:
        return text
    if not math.isfinite(number):
        return None
    return int(number) if re.fullmatch(r"[+-]?\d+", text.strip()) else number


def load_traits(path: Path) -> Product:
    with open(path, newline="", encoding="utf-8") as fh:
        rows = [{k: _value(v or "") for k, v in row.items()} for row in csv.DictReader(fh)]
    return Product("traits", path, rows=rows)


def cloud_camera(stem: str, frames: list[dict]) -> tuple[str, str] | None:
    """Stereo clouds (``stereo_<trigger>[_raw].ply``) are in their left eye's frame; other clouds
    (turntable models) in the run's world."""
    from host.runs import file_safe

    for frame in frames:
        name = f"stereo_{file_safe(frame.get('trigger_id'))}"
        if frame.get("stream") == "left" and stem in (name, f"{name}_raw"):
            return frame["camera"], "left"
    return None


def run_products(run_dir: Path, frames: list[dict] | None = None) -> Iterator[Product]:
    """Every product file of the run, typed; an unreadable one is logged and left out (named)."""
    folder = Path(run_dir) / "products"
    if not folder.is_dir():
        return
    for path in sorted(p for p in folder.iterdir() if p.is_file()):
        suffix = path.suffix.lower()
        try:
            if suffix == ".ply":
                item = load_mesh(path) if _ply_faces(path) else load_cloud(path)
                item.camera = cloud_camera(path.stem, frames or [])
                yield item
            elif suffix in (".glb", ".obj"):
                yield load_mesh(path)
            elif suffix == ".csv":
                yield load_traits(path)
            elif suffix == ".json":
                yield Product("summary", path)
            elif suffix == ".png":
                yield Product("picture", path)
        except (StorageError, OSError, ValueError) as exc:
            log.error("product not exported: unreadable", file=str(path), error=str(exc))


def exportable_run(run_dir: str | Path) -> RecordedRun:
    run = load_run(run_dir)
    if not run.frames:
        raise StorageError(f"{run_dir}: the run holds no frames to export")
    return run


@contextlib.contextmanager
def atomic_output(target: Path, tmp_suffix: str = ".tmp") -> Iterator[Path]:
    """A temporary path beside ``target`` that replaces it when the block succeeds: a reader never
    sees half a file, and a failed export leaves neither a partial file nor the temporary one."""
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(target.name + tmp_suffix)
    try:
        yield tmp
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)


def write_bytes_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, data)


def run_events(run: RecordedRun) -> list[tuple[int, str, str]]:
    """The run's story as (time_ns, level, text): started, each step (when its first frame was taken,
    with the streams a frame set missed), ended (error level unless it completed)."""
    m = run.manifest
    first: dict[int, int] = {}
    for frame in run.frames:
        t_ns = int(frame.get("capture_ns") or 0)
        first[frame["step"]] = min(first.get(frame["step"], t_ns), t_ns)
    t0, t_end = min(first.values()), max(first.values())
    started = int(m.get("started_ns") or t0)
    steps = m.get("steps") or []
    events = [
        (started, "info", f"run {m.get('run_id')} of plan {m.get('plan_name')} started ({len(steps)} steps)")
    ]
    for step in steps if isinstance(steps, list) else []:
        index = step.get("index")
        if index not in first:
            events.append((t_end, "warn", f"step {index}: no frame stored"))
            continue
        text = f"step {index}: {step.get('label') or ''} {json.dumps(step.get('motion'))}".strip()
        missing = step.get("missing") or []
        events.append(
            (first[index], "warn" if missing else "info", text + (f"; missing {missing}" if missing else ""))
        )
    state = m.get("agent_state") or "unknown"
    text = f"run {state}: {m.get('received_frames')} of {m.get('expected_frames')} frames stored, status {m.get('status')}"
    if m.get("agent_error"):
        text += f"; error: {m['agent_error']}"
    events.append(
        (max(int(m.get("ended_ns") or t_end), started), "info" if state == "completed" else "error", text)
    )
    return sorted(events, key=lambda e: e[0])
