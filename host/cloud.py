"""Shared point-cloud helpers for the host pipelines (stereo, multi-view, RGB-D).

Everything works on plain numpy arrays: ``points`` is an (N, 3) float array in metres, ``colors`` an
(N, 3) uint8 RGB array (float colours in [0, 1] are accepted and converted), ``extra`` a dict of
per-point float scalars (temperature in degC, confidence, ...).

PLY files are written as ``binary_little_endian 1.0`` with one ``vertex`` element whose properties are
``float x, y, z``, then ``uchar red, green, blue`` when colours are given, then one ``float <name>``
per extra scalar, in dict order. ``read_ply`` reads those files back and also ASCII / big-endian PLY
from other tools (any scalar property type; elements other than ``vertex`` are skipped when they
come after it or are made of fixed-size scalar properties).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from agent.errors import ReconstructionError, StorageError

__all__ = [
    "PlyCloud",
    "DownsampledCloud",
    "write_ply",
    "read_ply",
    "statistical_outlier_removal",
    "voxel_downsample",
    "fit_plane_ransac",
    "rotation_between",
    "euclidean_clusters",
]

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
_PROPERTY_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


class PlyCloud(NamedTuple):
    points: np.ndarray  # (N, 3) float64
    colors: np.ndarray | None  # (N, 3) uint8 or None
    extra: dict[str, np.ndarray]  # other vertex properties, as stored


class DownsampledCloud(NamedTuple):
    points: np.ndarray
    colors: np.ndarray | None
    extra: dict[str, np.ndarray] | None


def _as_points(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    return points


def _as_colors(colors: np.ndarray, count: int) -> np.ndarray:
    colors = np.asarray(colors)
    if colors.shape != (count, 3):
        raise ValueError(f"colors must have shape ({count}, 3), got {colors.shape}")
    if colors.dtype == np.uint8:
        return colors
    if np.issubdtype(colors.dtype, np.floating):
        # float colours are taken as [0, 1] (Open3D convention)
        return np.clip(np.rint(colors * 255.0), 0, 255).astype(np.uint8)
    return np.clip(colors, 0, 255).astype(np.uint8)


def write_ply(
    path: str | Path,
    points: np.ndarray,
    colors: np.ndarray | None = None,
    extra: dict[str, np.ndarray] | None = None,
) -> Path:
    """Write a binary little-endian PLY point cloud; returns the path written."""
    path = Path(path)
    points = _as_points(points)
    count = len(points)
    # float32 keeps ~0.1 mm only up to ~1 km from the origin: georeferenced clouds are written as double
    coordinate = "<f8" if count and float(np.abs(points).max()) > 1e3 else "<f4"
    fields: list[tuple[str, str]] = [("x", coordinate), ("y", coordinate), ("z", coordinate)]
    columns: dict[str, np.ndarray] = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2]}
    if colors is not None:
        rgb = _as_colors(colors, count)
        for i, name in enumerate(("red", "green", "blue")):
            fields.append((name, "u1"))
            columns[name] = rgb[:, i]
    for name, values in (extra or {}).items():
        if not _PROPERTY_NAME.match(name) or name in columns:
            raise ValueError(f"extra property name {name!r} is not a valid, unused PLY property name")
        values = np.asarray(values).reshape(-1)
        if len(values) != count:
            raise ValueError(f"extra property {name!r} has {len(values)} values for {count} points")
        fields.append((name, "<f4"))
        columns[name] = values
    record = np.empty(count, dtype=np.dtype(fields))
    for name, values in columns.items():
        record[name] = values
    ply_type = {"<f4": "float", "<f8": "double", "u1": "uchar"}
    header = [
        "ply",
        "format binary_little_endian 1.0",
        "comment written by phenorig host.cloud",
        f"element vertex {count}",
    ]
    header += [f"property {ply_type[dtype]} {name}" for name, dtype in fields]
    header.append("end_header")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as handle:
        handle.write(("\n".join(header) + "\n").encode("ascii"))
        handle.write(record.tobytes())
    return path


def _parse_header(handle) -> tuple[str, list[dict]]:
    first = handle.readline()
    if first.strip() != b"ply":
        raise StorageError(f"{handle.name}: not a PLY file (no 'ply' magic)")
    fmt = None
    elements: list[dict] = []
    while True:
        line = handle.readline()
        if not line:
            raise StorageError(f"{handle.name}: PLY header has no end_header")
        words = line.decode("ascii", errors="replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "end_header":
            break
        if words[0] == "format":
            fmt = words[1] if len(words) > 1 else None
        elif words[0] == "element":
            if len(words) < 3 or not words[2].isdigit():
                raise StorageError(f"{handle.name}: bad PLY element line {line.strip()[:60]!r}")
            elements.append({"name": words[1], "count": int(words[2]), "props": []})
        elif words[0] == "property":
            if not elements:
                raise StorageError(f"{handle.name}: PLY property before any element")
            if len(words) < 3 or (words[1] == "list" and len(words) < 5):
                raise StorageError(f"{handle.name}: bad PLY property line {line.strip()[:60]!r}")
            if words[1] == "list":
                elements[-1]["props"].append(("list", words[4], words[2], words[3]))
            else:
                if words[1] not in _PLY_TYPES:
                    raise StorageError(f"{handle.name}: unknown PLY type {words[1]!r}")
                elements[-1]["props"].append(("scalar", words[2], words[1]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise StorageError(f"{handle.name}: unsupported PLY format {fmt!r}")
    return fmt, elements


def _read_ascii_vertices(handle, path: Path, count: int, dtype: np.dtype) -> np.ndarray:
    width = len(dtype.names)
    rows = []
    for index in range(count):
        words = handle.readline().split()
        if not words:
            raise StorageError(f"{path}: PLY vertex data is truncated ({index} of {count} vertices)")
        if len(words) < width:
            raise StorageError(f"{path}: PLY vertex {index} has {len(words)} values, the header says {width}")
        rows.append(words[:width])
    try:
        table = np.array(rows, dtype=np.float64).reshape(count, width)
    except ValueError as exc:
        raise StorageError(f"{path}: PLY vertex data is not numeric ({exc})") from None
    vertex = np.empty(count, dtype=dtype)
    for i, name in enumerate(dtype.names):
        vertex[name] = table[:, i]
    return vertex


def read_ply(path: str | Path) -> PlyCloud:
    """Read the vertices of a PLY file: xyz as float64 (georeferenced coordinates keep their
    millimetres), rgb as uint8 (if present), other properties as stored."""
    path = Path(path)
    file_size = path.stat().st_size
    with open(path, "rb") as handle:
        fmt, elements = _parse_header(handle)
        endian = ">" if fmt == "binary_big_endian" else "<"
        vertex = None
        for element in elements:
            is_list = any(p[0] == "list" for p in element["props"])
            if element["name"] == "vertex":
                if is_list:
                    raise StorageError(f"{path}: list properties in the vertex element are not supported")
                dtype = np.dtype([(p[1], endian + _PLY_TYPES[p[2]]) for p in element["props"]])
                if fmt == "ascii":
                    vertex = _read_ascii_vertices(handle, path, element["count"], dtype)
                else:
                    need = dtype.itemsize * element["count"]
                    if need > file_size - handle.tell():  # also guards against a huge bogus count
                        raise StorageError(
                            f"{path}: PLY vertex data is truncated (header says {element['count']} "
                            f"vertices = {need} bytes, the file has {file_size - handle.tell()} left)"
                        )
                    vertex = np.frombuffer(handle.read(need), dtype=dtype)
                break
            # skip an element stored before the vertices
            if fmt == "ascii":
                for _ in range(element["count"]):
                    handle.readline()
            elif is_list:
                raise StorageError(f"{path}: cannot skip list element {element['name']!r} before vertices")
            else:
                record_size = sum(np.dtype(_PLY_TYPES[p[2]]).itemsize for p in element["props"])
                handle.seek(record_size * element["count"], 1)
    if vertex is None:
        raise StorageError(f"{path}: PLY file has no vertex element")
    names = vertex.dtype.names
    if not {"x", "y", "z"} <= set(names):
        raise StorageError(f"{path}: PLY vertices lack x/y/z")
    points = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1).astype(np.float64)
    colors = None
    if {"red", "green", "blue"} <= set(names):
        colors = np.stack([vertex["red"], vertex["green"], vertex["blue"]], axis=1)
        if colors.dtype != np.uint8:
            colors = np.clip(colors, 0, 255).astype(np.uint8)
    skip = {"x", "y", "z", "red", "green", "blue"}
    extra = {name: np.array(vertex[name]) for name in names if name not in skip}
    return PlyCloud(points, colors, extra)


# Ours, not Open3D's remove_statistical_outlier: bench/library_bench.py measures Open3D only 1.3x faster
# on 200k points and not the same result (99.99 % of the decisions: it counts the point itself among its
# neighbours and uses the sample std); the thermal and stem figures rest on this exact rule.
def statistical_outlier_removal(points: np.ndarray, k: int = 50, std_ratio: float = 0.5) -> np.ndarray:
    """Boolean keep-mask: a point is kept when its mean distance to its k nearest neighbours is at most
    the cloud's mean of that figure plus ``std_ratio`` standard deviations."""
    points = _as_points(points)
    if len(points) <= 1:
        return np.ones(len(points), dtype=bool)
    k = min(k, len(points) - 1)
    distances, _ = cKDTree(points).query(points, k=k + 1, workers=-1)
    mean_distance = distances[:, 1:].mean(axis=1)  # column 0 is the point itself
    limit = mean_distance.mean() + std_ratio * mean_distance.std()
    return mean_distance <= limit


# Ours, not Open3D's voxel_down_sample (5x faster in bench/library_bench.py): Open3D's point cloud cannot
# carry the per-point scalars averaged here (temperature, confidence) and anchors its grid elsewhere,
# so the points differ (86.6k vs 88.9k on the bench cloud).
def voxel_downsample(
    points: np.ndarray,
    voxel_size: float,
    colors: np.ndarray | None = None,
    extra: dict[str, np.ndarray] | None = None,
) -> DownsampledCloud:
    """One point per occupied voxel: the mean of its points (and of their colours and extra scalars)."""
    points = _as_points(points)
    if voxel_size <= 0:
        raise ValueError("voxel_size must be positive")
    if len(points) == 0:
        return DownsampledCloud(
            points.copy(),
            None if colors is None else np.zeros((0, 3), np.uint8),
            None if extra is None else {k: np.asarray(v)[:0] for k, v in extra.items()},
        )
    cells = np.floor((points - points.min(axis=0)) / voxel_size).astype(np.int64)
    _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)

    def cell_mean(values: np.ndarray) -> np.ndarray:
        values = np.asarray(values, dtype=np.float64)
        flat = values.reshape(len(values), -1)
        sums = np.zeros((len(counts), flat.shape[1]))
        np.add.at(sums, inverse, flat)
        means = sums / counts[:, None]
        return means.reshape((len(counts),) + values.shape[1:])

    out_points = cell_mean(points).astype(
        points.dtype if np.issubdtype(points.dtype, np.floating) else np.float64
    )
    out_colors = None
    if colors is not None:
        rgb = _as_colors(colors, len(points))
        out_colors = np.clip(np.rint(cell_mean(rgb)), 0, 255).astype(np.uint8)
    out_extra = None
    if extra is not None:
        out_extra = {
            name: cell_mean(np.asarray(v).reshape(-1)).astype(np.float32) for name, v in extra.items()
        }
    return DownsampledCloud(out_points, out_colors, out_extra)


def _plane_from_points(points: np.ndarray) -> tuple[np.ndarray, float]:
    centroid = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centroid, full_matrices=False)
    normal = vt[-1]
    return normal, -float(normal @ centroid)


# Ours for now: Open3D's segment_plane finds the same plane (0.00 deg apart, 99.97 % of the inliers)
# 6x faster in bench/library_bench.py, but its random samples differ, so the floor, belt and ground
# masks of four pipelines (turntable, traits, conveyor, thermal) would move by a few points: a switch
# for when their owners re-measure their figures with it.
def fit_plane_ransac(
    points: np.ndarray, threshold: float, iterations: int = 1000, seed: int = 0
) -> tuple[np.ndarray, float, np.ndarray]:
    """Plane ``normal . x + d = 0`` with the most points within ``threshold``; least-squares refit on the
    inliers. Returns (unit normal, d, boolean inlier mask)."""
    points = _as_points(points).astype(np.float64)
    if len(points) < 3:
        raise ReconstructionError(f"plane fit: need at least 3 points, got {len(points)}")
    rng = np.random.default_rng(seed)
    best_count, best_mask = -1, None
    batch = 256
    for start in range(0, iterations, batch):
        n = min(batch, iterations - start)
        picks = np.stack([rng.choice(len(points), 3, replace=False) for _ in range(n)])
        a, b, c = points[picks[:, 0]], points[picks[:, 1]], points[picks[:, 2]]
        normals = np.cross(b - a, c - a)
        norms = np.linalg.norm(normals, axis=1)
        good = norms > 1e-12  # skip degenerate (collinear) samples
        if not good.any():
            continue
        normals = normals[good] / norms[good, None]
        offsets = -np.einsum("ij,ij->i", normals, a[good])
        # score hypotheses in chunks to bound memory on large clouds
        for i in range(len(normals)):
            mask = np.abs(points @ normals[i] + offsets[i]) <= threshold
            count = int(mask.sum())
            if count > best_count:
                best_count, best_mask = count, mask
    if best_mask is None or best_count < 3:
        raise ReconstructionError("plane fit: no plane hypothesis found (points collinear?)")
    normal, d = _plane_from_points(points[best_mask])
    inliers = np.abs(points @ normal + d) <= threshold
    if inliers.sum() >= 3:
        normal, d = _plane_from_points(points[inliers])
        inliers = np.abs(points @ normal + d) <= threshold
    return normal, d, inliers


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3x3 rotation taking the direction of ``a`` onto the direction of ``b`` (Rodrigues' formula)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 or nb == 0:
        raise ValueError("rotation_between needs non-zero vectors")
    a, b = a / na, b / nb
    axis = np.cross(a, b)
    sin_angle = np.linalg.norm(axis)
    cos_angle = float(np.clip(a @ b, -1.0, 1.0))
    if sin_angle < 1e-12:
        if cos_angle > 0:
            return np.eye(3)
        # opposite vectors: turn by pi about any axis orthogonal to a
        helper = np.eye(3)[np.argmin(np.abs(a))]
        axis = np.cross(a, helper)
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    axis /= sin_angle
    skew = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + sin_angle * skew + (1.0 - cos_angle) * skew @ skew


# Ours: same partition as Open3D's cluster_dbscan(eps, min_points=1) and scikit-learn's DBSCAN, about
# as fast as Open3D's (0.7-1.5x its time across runs of bench/library_bench.py) and 5-11x faster than
# scikit-learn's.
# the pairs' list and its graph take ~50 bytes a pair: 100 M pairs is ~5 GB. A cloud much denser than
# its radius (a pose-less rig gone wrong, fresh seed 3148: a hull box of 185 blocks) asked for more than
# the machine's 24 GB and ended the process with std::bad_alloc instead of a refusal
MAX_CLUSTER_PAIRS = 100_000_000


def _refuse_too_many_pairs(tree: cKDTree, points: np.ndarray, radius: float) -> None:
    """A ReconstructionError when linking ``points`` within ``radius`` would take more than
    MAX_CLUSTER_PAIRS pairs: estimated from a sample first (cheap), counted exactly only when the
    estimate comes near the limit."""
    count = len(points)
    sample = np.random.default_rng(0).choice(count, size=min(count, 2000), replace=False)
    neighbours = tree.query_ball_point(points[sample], radius, return_length=True)
    if float(np.mean(neighbours)) * count / 2.0 < MAX_CLUSTER_PAIRS / 10:
        return
    pairs = (int(tree.count_neighbors(tree, radius)) - count) // 2  # ordered pairs, self included
    if pairs > MAX_CLUSTER_PAIRS:
        raise ReconstructionError(
            f"cloud/clusters: {count} points linked within {radius * 1e3:.1f} mm make {pairs:.3g} pairs "
            f"(> {MAX_CLUSTER_PAIRS:.0e}): the cloud is far denser than its clustering radius (a wrong "
            "scale or a runaway reconstruction?)"
        )


def euclidean_clusters(points: np.ndarray, radius: float, min_size: int = 1) -> np.ndarray:
    """Label each point by its connected component, two points being linked when closer than
    ``radius``. Labels run 0, 1, ... from the largest cluster down; clusters smaller than
    ``min_size`` get -1."""
    points = _as_points(points)
    if not (np.isfinite(radius) and radius >= 0):
        raise ValueError(f"euclidean clusters: the radius must be a finite number >= 0, got {radius}")
    count = len(points)
    labels = np.full(count, -1, dtype=np.int64)
    if count == 0:
        return labels
    tree = cKDTree(points)
    _refuse_too_many_pairs(tree, points, radius)
    pairs = tree.query_pairs(radius, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])), shape=(count, count))
    _, components = connected_components(graph, directed=False)
    sizes = np.bincount(components)
    order = np.argsort(-sizes, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    labels = rank[components]
    labels[sizes[components] < min_size] = -1
    return labels
