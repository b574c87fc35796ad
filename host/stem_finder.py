"""Stems found by geometry in a stereo cloud, whatever their colour: ground plane, then upright columns.

1. **Ground**: RANSAC over the whole cloud for the plane with the most points whose normal lies within
   ``max_ground_tilt_deg`` of the camera's "up" (image -y for a rig camera held upright). Soil of any
   colour is a plane; bark, leaves and sky are not.
2. **Window**: the points between 1.5 cm above the ground and the top of the measuring band plus a
   margin, in ground coordinates (u, v across the ground, h up).
3. **Clusters**: Euclidean clusters of a thinned copy (3D: stems side by side at different depths stay
   apart even where they overlap in the image).
4. **Columns**: inside each cluster the window is cut into 1 cm height slices and each slice into 2-D
   blobs; blobs are chained upward when they sit where the chain's last blob sat (a stem moves a few
   millimetres per slice even when it leans, a leaf moves by centimetres). A chain present in most
   slices is a stem; its points are those nearest to its fitted line. Leaves make short chains and are
   left to the per-stem fit (which drops flat patches and widened slices); a leaf touching two stems
   no longer merges them, the two columns split the cluster.

Colour is not used to find a stem. It is learnt per stem from the scene (``stem_colour_model``) and
only used as a hint to drop clearly different points (a green leaf on a brown stem) before the fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from agent.errors import ReconstructionError
from host.cloud import euclidean_clusters, voxel_downsample

CAMERA_UP = (0.0, -1.0, 0.0)  # a rig camera held upright: image rows grow downwards


@dataclass
class Column:
    """One upright column (candidate stem) of a cluster."""

    point_index: np.ndarray  # indices into the cloud given to ``find_columns``
    slices_present: int
    slices_total: int
    lean_deg: float
    width_m: float  # median blob width across the slices

    @property
    def persistence(self) -> float:
        return self.slices_present / max(self.slices_total, 1)


def fit_ground_geometric(
    points: np.ndarray,
    up_hint=CAMERA_UP,
    max_ground_tilt_deg: float = 40.0,
    threshold_m: float = 0.006,
    iterations: int = 400,
    seed: int = 0,
) -> tuple[np.ndarray, float, np.ndarray]:
    """Ground plane n.x + d = 0 (n towards the camera, d > 0) with the most inliers among the planes
    within ``max_ground_tilt_deg`` of ``up_hint``; returns (n, d, inlier mask of ``points``)."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) < 100:
        raise ReconstructionError(f"stems: only {len(points)} points, cannot place the ground")
    rng = np.random.default_rng(seed)
    sample = points if len(points) <= 30_000 else points[rng.choice(len(points), 30_000, replace=False)]
    up = np.asarray(up_hint, float) / np.linalg.norm(up_hint)
    cos_limit = np.cos(np.radians(max_ground_tilt_deg))
    picks = rng.integers(0, len(sample), (iterations, 3))
    a, b, c = sample[picks[:, 0]], sample[picks[:, 1]], sample[picks[:, 2]]
    normals = np.cross(b - a, c - a)
    norms = np.linalg.norm(normals, axis=1)
    good = norms > 1e-12
    normals[good] /= norms[good, None]
    good &= np.abs(normals @ up) >= cos_limit
    if not good.any():
        raise ReconstructionError("stems: no ground-like plane in the cloud (is the soil in view?)")
    normals, anchors = normals[good], a[good]
    offsets = -np.einsum("ij,ij->i", normals, anchors)
    counts = [
        int((np.abs(sample @ n + d) <= threshold_m).sum()) for n, d in zip(normals, offsets, strict=True)
    ]
    best = int(np.argmax(counts))
    inliers = np.abs(points @ normals[best] + offsets[best]) <= threshold_m
    centroid = points[inliers].mean(axis=0)
    _, _, vt = np.linalg.svd(
        points[inliers][:: max(1, int(inliers.sum()) // 20000)] - centroid, full_matrices=False
    )
    normal = vt[2]
    d = -float(normal @ centroid)
    if d < 0:  # the camera (origin) lies above the ground: n.0 + d > 0
        normal, d = -normal, -d
    inliers = np.abs(points @ normal + d) <= threshold_m
    if inliers.sum() < 100:
        raise ReconstructionError(f"stems: the ground plane has only {int(inliers.sum())} points")
    return normal, d, inliers


def ground_basis(normal: np.ndarray) -> np.ndarray:
    """3x3 rows (e1, e2, n): e1 along the camera's x projected on the ground, e2 = n x e1."""
    normal = np.asarray(normal, float)
    e1 = np.array([1.0, 0.0, 0.0]) - normal[0] * normal
    if np.linalg.norm(e1) < 1e-6:
        e1 = np.array([0.0, 0.0, 1.0]) - normal[2] * normal
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(normal, e1), normal])


def _slice_blobs(uv: np.ndarray, radius_m: float, min_points: int) -> list[tuple[np.ndarray, float]]:
    """2-D blobs of one height slice: (median position, width) each."""
    if len(uv) < min_points:
        return []
    labels = euclidean_clusters(np.column_stack([uv, np.zeros(len(uv))]), radius_m, min_size=min_points)
    blobs = []
    for label in range(labels.max() + 1):
        members = uv[labels == label]
        low, high = np.percentile(members, [5, 95], axis=0)
        blobs.append((np.median(members, axis=0), float(np.max(high - low))))
    return blobs


def _chain(
    slices: list[list[tuple[np.ndarray, float]]], step_m: float
) -> list[list[tuple[int, np.ndarray, float]]]:
    """Chain blobs upward: a blob joins the chain whose last blob lies within a few millimetres (plus a
    share of the blob's width) of it, one or two slices below; else it starts a chain."""
    chains: list[list[tuple[int, np.ndarray, float]]] = []
    for index, blobs in enumerate(slices):
        taken: set[int] = set()
        for centre, width in sorted(blobs, key=lambda b: b[1]):
            best, best_distance = None, np.inf
            for number, chain in enumerate(chains):
                last_index, last_centre, last_width = chain[-1]
                if number in taken or not 0 < index - last_index <= 2:
                    continue
                tolerance = step_m * 0.8 * (index - last_index) + 0.25 * min(width, last_width)
                distance = float(np.linalg.norm(centre - last_centre))
                if distance <= tolerance and distance < best_distance:
                    best, best_distance = number, distance
            if best is None:
                chains.append([(index, centre, width)])
                taken.add(len(chains) - 1)
            else:
                chains[best].append((index, centre, width))
                taken.add(best)
    return chains


def find_columns(
    uvh: np.ndarray,
    slice_m: float = 0.01,
    blob_radius_m: float = 0.004,
    min_persistence: float = 0.5,
    max_lean_deg: float = 35.0,
) -> list[Column]:
    """Upright columns in one cluster given in ground coordinates (u, v, h)."""
    h = uvh[:, 2]
    edges = np.arange(h.min(), h.max() + slice_m, slice_m)
    slice_of = np.clip(np.floor((h - h.min()) / slice_m).astype(int), 0, max(len(edges) - 2, 0))
    total = int(slice_of.max()) + 1
    slices = [_slice_blobs(uvh[slice_of == i, :2], blob_radius_m, 5) for i in range(total)]
    columns, lines = [], []
    for chain in _chain(slices, 0.006):
        present = len({i for i, _, _ in chain})
        if present < max(3, min_persistence * total):
            continue
        heights = np.array([h.min() + (i + 0.5) * slice_m for i, _, _ in chain])
        centres = np.array([c for _, c, _ in chain])
        slope, intercept = np.polyfit(heights, centres, 1) if len(chain) > 1 else (np.zeros(2), centres[0])
        lean = float(np.degrees(np.arctan(np.linalg.norm(slope))))
        if lean > max_lean_deg:
            continue
        lines.append((slope, intercept))
        columns.append(
            Column(np.zeros(0, int), present, total, lean, float(np.median([w for _, _, w in chain])))
        )
    if not columns:
        return []
    # every point to the column whose line passes nearest at its height; far points (leaf tips) to none
    distances = np.stack(
        [np.linalg.norm(uvh[:, :2] - (h[:, None] * slope + intercept), axis=1) for slope, intercept in lines]
    )
    nearest = np.argmin(distances, axis=0)
    for number, column in enumerate(columns):
        reach = 1.5 * column.width_m + 0.01
        column.point_index = np.nonzero((nearest == number) & (distances[number] <= reach))[0]
    return columns


def stem_candidates(
    points: np.ndarray,
    normal: np.ndarray,
    d: float,
    window_m: tuple[float, float],
    cluster_radius_m: float = 0.004,
    min_points: int = 400,
) -> tuple[list[tuple[np.ndarray, Column]], list[dict]]:
    """(indices into ``points``, column) of every upright column in the height window above the ground,
    and the upright clusters in which no measurable column was found (each with its reason and centre:
    something stands there that was not measured, and the caller must say so)."""
    height = points @ normal + d
    in_window = np.nonzero((height >= window_m[0]) & (height <= window_m[1]))[0]
    if len(in_window) < min_points:
        return [], []
    basis = ground_basis(normal)
    uvh = points[in_window] @ basis.T
    uvh[:, 2] = height[in_window]
    thinned = voxel_downsample(uvh, cluster_radius_m / 2).points
    labels_thinned = euclidean_clusters(thinned, cluster_radius_m, min_size=5)
    _, nearest = cKDTree(thinned).query(uvh, workers=2)
    labels = labels_thinned[nearest]
    found, unexplained = [], []
    for cluster in range(labels.max() + 1):
        members = np.nonzero(labels == cluster)[0]
        if len(members) < min_points:
            continue
        sub = thinned[labels_thinned == cluster]
        _, owner = cKDTree(sub).query(uvh[members], workers=2)
        assigned = np.zeros(len(members), bool)
        for column in find_columns(sub):
            # back from the thinned copy to every cloud point of the column's cells
            chosen = np.zeros(len(sub), bool)
            chosen[column.point_index] = True
            assigned |= chosen[owner]
            picked = members[chosen[owner]]
            if len(picked) >= min_points:
                found.append((in_window[picked], column))
        rest = members[~assigned]
        rest_height = np.ptp(uvh[rest, 2]) if len(rest) else 0.0
        if len(rest) >= min_points and rest_height >= 0.5 * (window_m[1] - window_m[0]):
            unexplained.append(
                {
                    "points": int(len(rest)),
                    "reason": f"{len(rest)} points standing {1000 * rest_height:.0f} mm tall with no "
                    "measurable stem column (crossing or hidden stems?)",
                    "centre_m": points[in_window[rest]].mean(axis=0).tolist(),
                    "width_m": float(
                        2
                        * np.percentile(
                            np.linalg.norm(uvh[rest, :2] - np.median(uvh[rest, :2], axis=0), axis=1), 98
                        )
                    ),
                }
            )
    return found, unexplained


def stem_colour_model(colors: np.ndarray, core: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lab mean and covariance of a stem's own colour, learnt from its ``core`` points."""
    lab = cv2.cvtColor(np.ascontiguousarray(colors, np.uint8).reshape(-1, 1, 3), cv2.COLOR_RGB2LAB).reshape(
        -1, 3
    )
    sample = lab[core].astype(np.float64)
    return sample.mean(axis=0), np.cov(sample.T) + np.eye(3) * 4.0


def colour_outliers(
    colors: np.ndarray, model: tuple[np.ndarray, np.ndarray], limit: float = 5.0
) -> np.ndarray:
    """True where a colour lies more than ``limit`` Mahalanobis units from the stem's own colour."""
    mean, covariance = model
    lab = cv2.cvtColor(np.ascontiguousarray(colors, np.uint8).reshape(-1, 1, 3), cv2.COLOR_RGB2LAB).reshape(
        -1, 3
    )
    offset = lab.astype(np.float64) - mean
    distance = np.sqrt(np.einsum("ni,ij,nj->n", offset, np.linalg.inv(covariance), offset))
    return distance > limit
