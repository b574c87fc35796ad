"""``python -m host register-twin PARTIAL TWIN [--out FILE.json]``: a partial RGB-D tuber cloud onto its
complete twin (the SfM / turntable model of the same tuber), no manual step.

PARTIAL: a coloured cloud (``.ply``, ``.pcd``, ``.xyz``), e.g. a ``tuber_NNN.ply`` of the conveyor
pipeline, which is in the belt frame (metres, z up from the belt at z = 0): that frame is the default
(``--partial-frame belt``) and lets the registration use the belt contact (the belt side of a tuber is
never seen, so the view must land on the twin's upper half); ``--partial-frame free`` for a cloud in any
other frame. TWIN: a coloured mesh (``.ply`` with faces, ``.obj``, ``.off``, ``.glb``/``.gltf``: its
surface is sampled evenly by area, colours interpolated) or a coloured cloud. Units: metres unless
``--partial-units`` / ``--twin-units mm``.

Writes the result JSON (4x4 transform taking the partial cloud onto the twin, RMSE, one-way Chamfer,
candidates, ``trustworthy``, ``reasons``, ``quality``) and prints one summary line. Bad input ends in the
host CLI's one error line, exit 2.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from agent.errors import StorageError
from host.cli_types import existing_file, finite_float

MESH_SUFFIXES = (".obj", ".off", ".stl", ".glb", ".gltf")
CLOUD_SUFFIXES = (".ply", ".pcd", ".xyz", ".txt", ".csv", ".pts")
UNITS = {"m": 1.0, "mm": 0.001}
TUBER_EXTENT_M = (0.01, 0.4)  # bounding-box diagonal of anything this registration is for
TWIN_SAMPLES = 150_000


def _ply_faces(path: Path) -> int:
    """Number of faces a PLY header declares (0 for a point cloud)."""
    with open(path, "rb") as handle:
        for _ in range(200):
            line = handle.readline()
            if not line or line.strip() == b"end_header":
                break
            words = line.split()
            if len(words) == 3 and words[0] == b"element" and words[1] == b"face" and words[2].isdigit():
                return int(words[2])
    return 0


def _read_mesh_samples(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Points sampled evenly by area on a mesh file, with interpolated vertex colours (None without)."""
    import open3d as o3d

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) == 0 or len(mesh.vertices) < 3:
        raise StorageError(f"{path}: not a mesh (no triangles could be read)")
    vertices = np.asarray(mesh.vertices)
    if not np.isfinite(vertices).all():
        raise StorageError(f"{path}: the mesh has non-finite vertex coordinates")
    faces = np.asarray(mesh.triangles)
    corners = vertices[faces]  # (F, 3, 3)
    area = 0.5 * np.linalg.norm(
        np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1
    )
    if not area.sum() > 0:
        raise StorageError(f"{path}: the mesh has no surface area (degenerate triangles)")
    return sample_surface(
        corners, area, np.asarray(mesh.vertex_colors)[faces] if mesh.has_vertex_colors() else None
    )


def sample_surface(corners: np.ndarray, area: np.ndarray, corner_colours: np.ndarray | None, seed: int = 0):
    """``TWIN_SAMPLES`` points uniform by area on triangles (F, 3, 3), with their colours interpolated
    from the corners' (F, 3, 3) in 0..1 (None without)."""
    rng = np.random.default_rng(seed)
    face = rng.choice(len(area), TWIN_SAMPLES, p=area / area.sum())
    r1, r2 = np.sqrt(rng.uniform(size=TWIN_SAMPLES)), rng.uniform(size=TWIN_SAMPLES)
    w = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)  # barycentric, uniform over the triangle
    points = np.einsum("nk,nkj->nj", w, corners[face])
    if corner_colours is None:
        return points, None
    colours = np.einsum("nk,nkj->nj", w, corner_colours[face])
    return points, np.clip(np.rint(colours * 255), 0, 255).astype(np.uint8)


def read_coloured(path: Path, role: str, units: str) -> tuple[np.ndarray, np.ndarray]:
    """(points in metres, uint8 RGB colours) of a cloud or mesh file; refuses what registration cannot use."""
    from host.files.cloud_io import read_cloud

    suffix = path.suffix.lower()
    if suffix in MESH_SUFFIXES or (suffix == ".ply" and _ply_faces(path) > 0):
        if role != "twin":
            raise StorageError(f"{path}: the partial view must be a point cloud, this is a mesh")
        points, colours = _read_mesh_samples(path)
    elif suffix in CLOUD_SUFFIXES:
        cloud = read_cloud(path)
        points, colours = cloud.points + cloud.offset, cloud.colors
    else:
        raise StorageError(
            f"{path}: unknown {role} format {suffix!r} (want {', '.join(CLOUD_SUFFIXES + MESH_SUFFIXES)})"
        )
    if colours is None:
        raise StorageError(f"{path}: the {role} has no colours (RGB per point or vertex is needed)")
    points = np.asarray(points, float) * UNITS[units]
    if len(points) < 100:
        raise StorageError(f"{path}: the {role} has {len(points)} points, registration needs >= 100")
    extent = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    if not TUBER_EXTENT_M[0] <= extent <= TUBER_EXTENT_M[1]:
        raise StorageError(
            f"{path}: the {role} spans {extent:.4g} m, not a tuber ({TUBER_EXTENT_M[0]:g}..{TUBER_EXTENT_M[1]:g}"
            f" m); wrong --{role}-units?"
        )
    return points, np.asarray(colours, np.uint8)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m host register-twin", description=__doc__)
    p.add_argument("partial", type=existing_file, help="the partial RGB-D cloud (e.g. tuber_001.ply)")
    p.add_argument("twin", type=existing_file, help="the complete twin: coloured mesh or cloud")
    p.add_argument("--out", type=Path, default=None, help="result JSON (default PARTIAL.registration.json)")
    p.add_argument(
        "--partial-frame",
        choices=("belt", "free"),
        default="belt",
        help="belt: the partial cloud is in the conveyor's belt frame (z up, belt at z = 0; default)",
    )
    p.add_argument("--partial-units", choices=tuple(UNITS), default="m")
    p.add_argument("--twin-units", choices=tuple(UNITS), default="m")
    p.add_argument(
        "--step-deg",
        type=finite_float(1.0, 45.0, unit="deg"),
        default=10.0,
        help="rotation search step about the pin (default 10)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    from host.registration import RegistrationOptions, register

    args = _parser().parse_args(argv)
    src, src_c = read_coloured(args.partial, "partial", args.partial_units)
    dst, dst_c = read_coloured(args.twin, "twin", args.twin_units)
    out = args.out or args.partial.with_suffix(".registration.json")
    if out.exists() and out.is_dir():
        raise StorageError(f"{out}: is a folder, give a file name for the result JSON")
    options = RegistrationOptions(step_deg=args.step_deg, belt_frame=args.partial_frame == "belt")
    result = register(src, src_c, dst, dst_c, options)
    data = result.to_dict()
    data["inputs"] = {
        "partial": str(args.partial),
        "twin": str(args.twin),
        "partial_frame": args.partial_frame,
    }
    from agent.fsutil import atomic_write

    atomic_write(out, json.dumps(data, indent=2, allow_nan=False).encode())
    print(
        f"rmse {data['rmse_mm']} mm, one-way Chamfer {data['chamfer_one_way_mm']} mm, pin "
        f"{'used' if result.pin_used else 'not found'}, trustworthy {result.trustworthy}"
        + (f" ({'; '.join(k.split(' = ')[0] for k in result.reasons)})" if result.reasons else "")
        + f"; {out}"
    )
    return 0
