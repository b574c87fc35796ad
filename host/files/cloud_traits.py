"""``python -m host cloud-traits CLOUD``: plant traits of a point cloud from any scanner.

Height (top above the base), width (largest horizontal distance between two points), convex-hull volume,
projected (top-view) area, and, when the cloud carries per-point leaf labels, the area of each leaf and
their sum. Coordinates are read in float64 and shifted by a recorded offset (``host.files.cloud_io``).

Leaf area: each leaf's points are projected onto their best-fit plane, triangulated there (Delaunay), and
triangles whose longest edge is over 3x the median one (across holes, concave outlines) are dropped; the area
is summed over the remaining triangles in 3D, so gentle curvature is kept. Projected area: the occupied
cells of a top-view grid whose cell is 5 median point spacings (about 6 points per cell on an
evenly sampled surface, so under 1 % of a covered area reads empty).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import Delaunay, QhullError, cKDTree

from agent.errors import ReconstructionError
from host.cli_types import bounded_int, finite_float
from host.files.cloud_io import LABEL_FIELDS, LoadedCloud, read_cloud
from host.traits import level_by_plane, plant_traits, plot_three_sides, write_traits

__all__ = ["cloud_traits", "leaf_area", "projected_area", "main_cloud_traits"]

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
UP_AXES = {"z": (0, 1, 2), "y": (0, 2, 1), "x": (1, 2, 0)}  # columns that become x, y, z (z up)
MAX_PLANT_HEIGHT_M = 10.0  # a cloud taller than this is another unit (mm read as m) or not a plant
MIN_POINTS = 20


def median_spacing(points: np.ndarray, sample: int = 20000) -> float:
    """Median distance to the nearest neighbour (on a fixed random subset for big clouds)."""
    if len(points) < 2:
        return 0.0
    pick = points
    if len(points) > sample:
        pick = points[np.random.default_rng(0).choice(len(points), sample, replace=False)]
    distances, _ = cKDTree(points).query(pick, k=2)
    return float(np.median(distances[:, 1]))


def projected_area(points: np.ndarray, cell: float) -> float:
    """Top-view area (m^2): occupied cells of a grid of side ``cell``."""
    if len(points) == 0 or cell <= 0:
        return 0.0
    cells = np.unique(np.floor(points[:, :2] / cell).astype(np.int64), axis=0)
    return float(len(cells) * cell * cell)


def leaf_area(points: np.ndarray, max_edge_factor: float = 3.0) -> float:
    """Surface area (m^2) of one leaf's points (see the module docstring)."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) < 3:
        return 0.0
    centred = points - points.mean(axis=0)
    _, _, axes = np.linalg.svd(centred, full_matrices=False)
    flat = centred @ axes[:2].T
    try:
        triangles = Delaunay(flat).simplices
    except QhullError:
        return 0.0
    corners = points[triangles]  # (T, 3, 3)
    edges = np.stack(
        [corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 1], corners[:, 0] - corners[:, 2]]
    )
    longest = np.linalg.norm(edges, axis=2).max(axis=0)
    # triangles across holes and concave outlines are much longer than the leaf's own mesh
    keep = longest <= max_edge_factor * float(np.median(longest))
    cross = np.cross(edges[0][keep], -edges[2][keep])
    return float(0.5 * np.linalg.norm(cross, axis=1).sum())


def _labels(cloud: LoadedCloud, field: str | None) -> tuple[str | None, np.ndarray | None]:
    if field:
        if field not in cloud.fields:
            raise ReconstructionError(
                f"cloud-traits/labels: the cloud has no field {field!r} (fields: {sorted(cloud.fields) or 'none'})"
            )
        return field, np.asarray(cloud.fields[field])
    for name in LABEL_FIELDS:
        if name in cloud.fields:
            return name, np.asarray(cloud.fields[name])
    return None, None


def cloud_traits(
    cloud: LoadedCloud,
    *,
    units: str = "m",
    up: str = "z",
    level: bool = False,
    base_z: float | None = None,
    label_field: str | None = None,
    ignore_labels: tuple[int, ...] = (0,),
    min_leaf_points: int = 10,
) -> dict[str, Any]:
    """Traits of ``cloud`` in metres, with ``trustworthy`` and ``quality``."""
    quality: list[str] = []
    scale = UNITS[units]
    points = cloud.points[:, UP_AXES[up]] * scale
    if len(points) < MIN_POINTS:
        raise ReconstructionError(f"cloud-traits/input: {len(points)} points (need at least {MIN_POINTS})")
    if cloud.dropped_non_finite:
        quality.append(f"input: {cloud.dropped_non_finite} points with NaN/inf coordinates dropped")
    transform = np.eye(4)
    if level:
        spacing = median_spacing(points)
        points, transform, inliers = level_by_plane(points, threshold=max(3 * spacing, 1e-4))
        if inliers.mean() < 0.05:
            quality.append(f"levelling: the ground plane holds only {inliers.mean():.1%} of the points")
    spacing = median_spacing(points)
    base = float(points[:, 2].min()) if base_z is None else float(base_z) * scale
    traits = plant_traits(points, base_z=base)
    traits["projected_area_m2"] = projected_area(points[points[:, 2] >= base], 5.0 * spacing)
    traits["point_spacing_m"] = spacing
    if traits["height_m"] > MAX_PLANT_HEIGHT_M:
        quality.append(
            f"units: the cloud is {traits['height_m']:.1f} m tall (> {MAX_PLANT_HEIGHT_M:g} m): "
            f"are its units {units!r}? (give --units mm or cm)"
        )
    if traits["height_m"] < 1e-3:
        quality.append(f"units: the cloud is {traits['height_m'] * 1e3:.3f} mm tall: wrong --units or --up?")
    name, labels = _labels(cloud, label_field)
    if labels is not None:
        traits["leaves"] = _leaf_traits(points, labels, ignore_labels, min_leaf_points, quality)
        traits["leaf_area_m2"] = float(sum(leaf["area_m2"] for leaf in traits["leaves"].values()))
        traits["leaf_count"] = len(traits["leaves"])
        traits["label_field"] = name
    summary: dict[str, Any] = {
        "traits": traits,
        "offset": [float(v) for v in cloud.offset],
        "offset_note": "subtracted from the file's coordinates (file units) before anything else",
        "units": units,
        "up": up,
        "levelling_transform": transform.tolist(),
        "quality": quality,
        "trustworthy": not quality,
    }
    return summary


def _leaf_traits(points, labels, ignore, min_points, quality) -> dict[str, dict[str, float]]:
    labels = np.asarray(labels)
    if labels.dtype.kind == "f" and not np.all(np.isfinite(labels)):
        raise ReconstructionError("cloud-traits/labels: the labels contain NaN/inf")
    leaves = {}
    for value in np.unique(labels):
        if value in ignore or value < 0:
            continue
        mask = labels == value
        if mask.sum() < min_points:
            quality.append(f"leaves: label {value:g} has {int(mask.sum())} points (< {min_points}), skipped")
            continue
        leaf = points[mask]
        leaves[f"{value:g}"] = {"area_m2": leaf_area(leaf), "points": int(mask.sum())}
    if not leaves:
        quality.append("leaves: the cloud has a label field but no labelled leaf")
    return leaves


def main_cloud_traits(argv: list[str]) -> int:
    """``python -m host cloud-traits CLOUD``: traits of a .ply/.pcd/.xyz cloud; prints a JSON summary."""
    parser = argparse.ArgumentParser(
        prog="python -m host cloud-traits", description=main_cloud_traits.__doc__
    )
    parser.add_argument("cloud", type=Path, help="the cloud (.ply, .pcd, or .xyz/.txt text rows)")
    parser.add_argument("--out", type=Path, help="products folder (default: CLOUD's folder / <name>_traits)")
    parser.add_argument("--units", choices=sorted(UNITS), default="m", help="units of the file's coordinates")
    parser.add_argument("--up", choices=sorted(UP_AXES), default="z", help="the file's up axis")
    parser.add_argument("--level", action="store_true", help="level the cloud on its dominant plane (ground)")
    parser.add_argument("--base-z", type=finite_float(-1e7, 1e7), help="height the plant is measured from")
    parser.add_argument(
        "--label-field", help=f"per-point leaf label field (default: first of {LABEL_FIELDS})"
    )
    parser.add_argument(
        "--ignore-label",
        type=bounded_int(-(2**31), 2**31),
        action="append",
        help="label value that is no leaf (default 0)",
    )
    parser.add_argument("--min-leaf-points", type=bounded_int(3, 10**7), default=10)
    args = parser.parse_args(argv)
    cloud = read_cloud(args.cloud)
    summary = cloud_traits(
        cloud,
        units=args.units,
        up=args.up,
        level=args.level,
        base_z=args.base_z,
        label_field=args.label_field,
        ignore_labels=tuple(args.ignore_label or (0,)),
        min_leaf_points=args.min_leaf_points,
    )
    out = args.out or args.cloud.parent / f"{args.cloud.stem}_traits"
    out.mkdir(parents=True, exist_ok=True)
    flat = {k: v for k, v in summary["traits"].items() if k != "leaves"}
    write_traits({**flat, "quality": summary["quality"], "trustworthy": summary["trustworthy"]}, out)
    (out / "cloud_traits.json").write_text(json.dumps(summary, indent=1))
    points = cloud.points[:, UP_AXES[args.up]] * UNITS[args.units]
    plot_three_sides(points - points.min(axis=0), cloud.colors, out / "cloud.png", title=f"{args.cloud.name}")
    summary["products"] = sorted(p.name for p in out.iterdir())
    print(json.dumps(summary, indent=1))
    return 0
