"""Plant and tuber traits from a cleaned, levelled, metric cloud or mesh; CSV/JSON and a picture.

- Levelling: a RANSAC plane (turntable top or pot rim) is rotated onto z = 0 with +z up (Rodrigues).
- Plant: height and width from the axis-aligned box after levelling (width = the larger horizontal
  extent), convex-hull volume and the H x W x W box volume.
- Tuber: the three axis lengths of the oriented bounding box along the solid's principal axes of
  inertia, surface area, volume,
  volume-to-surface ratio, aspect ratio (longest / shortest axis, plus elongation longest / middle),
  sphericity cbrt(36 pi V^2) / A (1 for a sphere) and convexity V / V(convex hull).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import structlog
from scipy.spatial import ConvexHull

from agent.errors import ReconstructionError
from host.cloud import euclidean_clusters, fit_plane_ransac, rotation_between, statistical_outlier_removal

__all__ = [
    "solid_moments",
    "principal_extents",
    "level_by_plane",
    "clean_cloud",
    "plant_traits",
    "tuber_traits",
    "write_traits",
    "plot_three_sides",
    "colour_noise_mask",
]

log = structlog.get_logger()


def level_by_plane(
    points: np.ndarray, threshold: float, up_hint=(0.0, 0.0, 1.0), seed: int = 0, iterations: int = 500
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fit the dominant plane and rotate it onto z = 0 with its normal along +z (the side of
    ``up_hint``). Returns (levelled points, 4x4 transform applied, inlier mask)."""
    normal, offset, inliers = fit_plane_ransac(points, threshold, iterations=iterations, seed=seed)
    if np.dot(normal, up_hint) < 0:
        normal, offset = -normal, -offset
    rotation = rotation_between(normal, np.array([0.0, 0.0, 1.0]))
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[2, 3] = offset  # after rotation the plane is z = -offset
    levelled = points @ rotation.T + transform[:3, 3]
    return levelled, transform, inliers


def colour_noise_mask(colors: np.ndarray, dark: int = 25, white: int = 235) -> np.ndarray:
    """Keep-mask dropping near-black and near-white points (edge noise against a light box)."""
    colors = np.asarray(colors)
    return ~((colors.max(axis=1) <= dark) | (colors.min(axis=1) >= white))


def clean_cloud(
    points: np.ndarray,
    colors: np.ndarray | None = None,
    *,
    k: int = 16,
    std_ratio: float = 2.0,
    cluster_radius: float | None = None,
    min_cluster_fraction: float = 0.01,
) -> np.ndarray:
    """Keep-mask after colour filtering, statistical outlier removal and keeping the largest Euclidean
    cluster (plus clusters of at least ``min_cluster_fraction`` of all points, for plants)."""
    points = np.asarray(points)
    keep = np.ones(len(points), dtype=bool)
    if colors is not None:
        keep &= colour_noise_mask(colors)
    idx = np.flatnonzero(keep)
    if len(idx) < k + 1:
        raise ReconstructionError(f"traits/clean-up: only {len(idx)} points left after colour filtering")
    inlier = statistical_outlier_removal(points[idx], k=k, std_ratio=std_ratio)
    idx = idx[inlier]
    if cluster_radius is None:
        spacing = np.median(np.linalg.norm(np.diff(np.sort(points[idx], axis=0), axis=0), axis=1))
        extent = float(np.max(np.ptp(points[idx], axis=0)))
        cluster_radius = max(extent / 50.0, 3.0 * spacing)
    labels = euclidean_clusters(
        points[idx], cluster_radius, min_size=max(1, int(min_cluster_fraction * len(idx)))
    )
    idx = idx[labels >= 0]
    out = np.zeros(len(points), dtype=bool)
    out[idx] = True
    return out


def plant_traits(points: np.ndarray, base_z: float = 0.0, inflation: float = 0.0) -> dict[str, float]:
    """Traits of a levelled plant cloud (z up, metres); ``base_z`` is the height the plant is measured
    from (pot rim or soil surface). ``inflation``: the cloud is a surface grown by this much on every
    side (see host.dense.visual_hull), taken off the extents. ``width_m`` is the largest horizontal
    distance between two points (independent of the plant's heading); ``width_x_m``/``width_y_m`` are
    the axis-aligned box sides."""
    points = np.asarray(points, dtype=np.float64)
    above = points[points[:, 2] >= base_z]
    if len(above) < 4:
        raise ReconstructionError("traits/plant: fewer than 4 points above the base plane")
    height = float(above[:, 2].max() - base_z - inflation)
    extent_x, extent_y = np.ptp(above[:, 0]) - 2 * inflation, np.ptp(above[:, 1]) - 2 * inflation
    width = _horizontal_diameter(above[:, :2]) - 2 * inflation
    try:
        hull_volume = float(ConvexHull(above).volume)
    except Exception as error:  # scipy raises QhullError for flat input
        raise ReconstructionError(f"traits/plant: convex hull failed ({error})") from None
    return {
        "height_m": height,
        "width_m": width,
        "width_x_m": float(extent_x),
        "width_y_m": float(extent_y),
        "convex_hull_volume_m3": hull_volume,
        "box_volume_m3": height * width * width,
        "points": int(len(above)),
    }


def solid_moments(vertices: np.ndarray, faces: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Volume, centroid and covariance (second central moment / volume) of the solid a closed,
    outward-oriented mesh encloses, summed over the signed tetrahedra (origin, triangle)."""
    a, b, c = (np.asarray(vertices, dtype=np.float64)[faces[:, i]] for i in range(3))
    signed = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    volume = signed.sum()
    centroid = (signed[:, None] * (a + b + c)).sum(axis=0) / (4.0 * volume)
    # second moment of a tetrahedron with one vertex at the origin: V/20 (sum v v^T + (sum v)(sum v)^T)
    total = a + b + c
    second = (
        np.einsum("i,ij,ik->jk", signed, a, a)
        + np.einsum("i,ij,ik->jk", signed, b, b)
        + np.einsum("i,ij,ik->jk", signed, c, c)
        + np.einsum("i,ij,ik->jk", signed, total, total)
    ) / 20.0
    covariance = second / volume - np.outer(centroid, centroid)
    return float(volume), centroid, covariance


def principal_extents(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lengths of the box aligned with the solid's principal axes of inertia (longest first) and the
    axes (rows). This is the oriented bounding box the sim ground truth states its axis lengths in."""
    _, centroid, covariance = solid_moments(vertices, faces)
    values, vectors = np.linalg.eigh(covariance)
    axes = vectors[:, np.argsort(values)[::-1]].T
    projected = (np.asarray(vertices) - centroid) @ axes.T
    return projected.max(axis=0) - projected.min(axis=0), axes


def tuber_traits(
    vertices: np.ndarray, faces: np.ndarray, volume: float | None = None
) -> dict[str, float | list[float]]:
    """Traits of a closed tuber mesh (metres). ``volume``: the solid's volume measured otherwise (the
    hull's field, host.dense.field_volume), used for the volume and the traits made from it; the
    mesh's own is kept as ``mesh_volume_m3``."""
    from host.dense import mesh_area, mesh_volume

    vertices = np.asarray(vertices, dtype=np.float64)
    mesh_volume_m3 = mesh_volume(vertices, faces)
    area = mesh_area(vertices, faces)
    if mesh_volume_m3 <= 0 or area <= 0:
        raise ReconstructionError(
            f"traits/tuber: mesh is not closed and outward-oriented (V={mesh_volume_m3:.3g})"
        )
    volume = mesh_volume_m3 if volume is None or not math.isfinite(volume) or volume <= 0 else float(volume)
    extents, axes = principal_extents(vertices, faces)
    hull_volume = float(ConvexHull(vertices).volume)
    return {
        "axis_lengths_m": [float(e) for e in extents],
        "length_m": float(extents[0]),
        "width_m": float(extents[1]),
        "thickness_m": float(extents[2]),
        "volume_m3": volume,
        "mesh_volume_m3": mesh_volume_m3,
        "surface_area_m2": area,
        "volume_to_surface_m": volume / area,
        "aspect_ratio": float(extents[0] / extents[2]),
        "elongation": float(extents[0] / extents[1]),
        "sphericity": float(np.cbrt(36.0 * math.pi * volume**2) / area),
        "convexity": volume / hull_volume,
        "convex_hull_volume_m3": hull_volume,
        "major_axis": [float(v) for v in axes[0]],
    }


def _horizontal_diameter(xy: np.ndarray) -> float:
    """Largest distance between two points of a 2-D set (on its convex hull)."""
    from scipy.spatial import ConvexHull as Hull2D
    from scipy.spatial.distance import pdist

    corners = xy[Hull2D(xy).vertices] if len(xy) >= 3 else xy
    return float(pdist(corners).max()) if len(corners) >= 2 else 0.0


def _flatten(traits: Mapping) -> dict[str, float | str]:
    flat = {}
    for key, value in traits.items():
        if isinstance(value, list | tuple):
            for i, item in enumerate(value):
                flat[f"{key}_{i}"] = item
        elif isinstance(value, Mapping):
            for sub, item in _flatten(value).items():
                flat[f"{key}.{sub}"] = item
        else:
            flat[key] = value
    return flat


def write_traits(traits: Mapping, products_dir: Path, stem: str = "traits") -> tuple[Path, Path]:
    """``traits.json`` (nested as given) and ``traits.csv`` (one header row, one value row)."""
    products_dir = Path(products_dir)
    products_dir.mkdir(parents=True, exist_ok=True)
    json_path = products_dir / f"{stem}.json"
    json_path.write_text(json.dumps(traits, indent=2, default=float))
    flat = _flatten(traits)
    csv_path = products_dir / f"{stem}.csv"
    with open(csv_path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(flat))
        writer.writeheader()
        writer.writerow(flat)
    return csv_path, json_path


def plot_three_sides(
    points: np.ndarray, colors: np.ndarray | None, path: Path, title: str = "", max_points: int = 60000
) -> Path:
    """PNG of a cloud seen from the front (x-z), the side (y-z) and the top (x-y), equal scales, mm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = np.asarray(points)
    if len(points) > max_points:
        pick = np.random.default_rng(0).choice(len(points), max_points, replace=False)
        points = points[pick]
        colors = None if colors is None else np.asarray(colors)[pick]
    shown = None if colors is None else np.asarray(colors) / 255.0
    fig, axes = plt.subplots(1, 3, figsize=(15, 5))
    for ax, (i, j), name in zip(
        axes, [(0, 2), (1, 2), (0, 1)], ["front (x-z)", "side (y-z)", "top (x-y)"], strict=True
    ):
        ax.scatter(
            points[:, i] * 1e3, points[:, j] * 1e3, s=0.3, c=shown if shown is not None else "tab:green"
        )
        ax.set_title(name)
        ax.set_xlabel("mm")
        ax.set_aspect("equal", adjustable="datalim")
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
