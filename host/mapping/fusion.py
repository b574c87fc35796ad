"""Volumetric integration (TSDF voxel blocks), the gravity-aligned map frame, filtering and OctoMap storage.

The keyframes are integrated into an Open3D ``VoxelBlockGrid`` TSDF at their optimised poses (every
keyframe sees each point of the row from ~15 nearby views, so the TSDF averages the D435i's noise), and its
zero crossing is the dense coloured cloud. The map frame is then turned so z is up: up is the mean
accelerometer vector rotated into the map (the vehicle's accelerations average out over a run), refined
by the floor plane (RANSAC), with z = 0 on the floor.

Filtering is the two stages of the seed system: pass-through (keep the target row: a band across the row
and a height range) and statistical outlier removal. OctoMap storage (``pyoctomap``, OcTree at
``octomap_m``) holds the occupied voxels of the filtered cloud; its memory is compared with the dense
cloud's and with the raw keyframe clouds a dense SLAM map without fusion keeps.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from host.mapping.odometry import Keyframe

POINT_BYTES = 15  # a dense cloud point: xyz float32 + rgb uint8


def integrate(keyframes: list[Keyframe], K: np.ndarray, voxel_m: float = 0.005, depth_max_m: float = 1.6):
    """TSDF of the keyframes -> (points (N, 3) float64, colours (N, 3) uint8), raw points seen."""
    import open3d as o3d

    core = o3d.core
    vbg = o3d.t.geometry.VoxelBlockGrid(
        ("tsdf", "weight", "color"),
        (core.float32, core.float32, core.float32),
        ((1), (1), (3)),
        voxel_m,
        8,
        60_000,
    )
    k_t = core.Tensor(K)
    raw = 0
    for kf in keyframes:
        depth = o3d.t.geometry.Image(core.Tensor(kf.depth_mm))
        color = o3d.t.geometry.Image(core.Tensor(np.ascontiguousarray(kf.color)))
        extrinsic = core.Tensor(np.linalg.inv(kf.pose))
        blocks = vbg.compute_unique_block_coordinates(depth, k_t, extrinsic, 1000.0, depth_max_m)
        vbg.integrate(blocks, depth, color, k_t, extrinsic, 1000.0, depth_max_m, 4.0)
        raw += int(np.count_nonzero((kf.depth_mm > 0) & (kf.depth_mm <= depth_max_m * 1000)))
    pcd = vbg.extract_point_cloud(3.0)
    pts = pcd.point.positions.numpy().astype(np.float64)
    cols = (np.clip(pcd.point.colors.numpy(), 0, 1) * 255 + 0.5).astype(np.uint8)
    order = np.lexsort(pts.T[::-1])  # the voxel hash map's order varies with thread timing: sorted, the
    return pts[order], cols[order], raw  # cloud is the same every run (RANSAC samples draw from it)


def gravity_frame(
    points: np.ndarray, up_map: np.ndarray, rng: np.random.Generator, tol_m: float = 0.01
) -> tuple[np.ndarray, dict[str, Any]]:
    """Map -> row frame (4x4): z along up, z = 0 on the floor plane (RANSAC among points whose height
    along the IMU's up is lowest). Returns the transform and a record of the fit."""
    up = up_map / np.linalg.norm(up_map)
    h = points @ up
    low = points[h < np.percentile(h, 12)]
    best, best_n = None, 0
    for _ in range(200):
        if len(low) < 3:
            break
        s = low[rng.choice(len(low), 3, replace=False)]
        n = np.cross(s[1] - s[0], s[2] - s[0])
        if np.linalg.norm(n) < 1e-9:
            continue
        n /= np.linalg.norm(n)
        if n @ up < 0:
            n = -n
        if n @ up < math.cos(math.radians(10)):
            continue
        count = int(np.sum(np.abs((low - s[0]) @ n) < tol_m))
        if count > best_n:
            best, best_n = (n, float(s[0] @ n)), count
    record: dict[str, Any] = {"imu_up_map": up.round(4).tolist(), "floor_inliers": best_n}
    if best is None:
        n, d = up, float(np.percentile(h, 1))
        record["floor"] = "not found: the lowest 1 % of points taken as the floor"
    else:
        n, d = best
        # least-squares refits on the plane's inliers among *all* points: the lowest-12 % subset cuts the
        # floor's depth noise at a percentile, keeps its lower tail and put the floor 4-7 mm low (tuning
        # seed 1: plants 1 cm too tall); each refit re-centres the band on the floor's noise
        for _ in range(3):
            inl = points[np.abs(points @ n - d) < tol_m]
            c = inl.mean(axis=0)
            n = np.linalg.svd(inl - c, full_matrices=False)[2][2]
            n = n if n @ up > 0 else -n
            d = float(c @ n)
        record["floor_tilt_from_imu_deg"] = round(math.degrees(math.acos(min(1.0, float(n @ up)))), 3)
    x = np.array([1.0, 0.0, 0.0]) - n[0] * n
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0.0, 1.0, 0.0]) - n[1] * n
    x /= np.linalg.norm(x)
    rot = np.stack([x, np.cross(n, x), n])
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = -rot @ (n * d)
    return out, record


def apply(t: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ t[:3, :3].T + t[:3, 3]


def statistical_filter(pts: np.ndarray, neighbours: int = 16, std_ratio: float = 2.0) -> np.ndarray:
    """Boolean mask of points kept by statistical outlier removal (Open3D)."""
    import open3d as o3d

    if len(pts) < neighbours + 1:
        return np.ones(len(pts), bool)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    _, kept = pcd.remove_statistical_outlier(neighbours, std_ratio)
    mask = np.zeros(len(pts), bool)
    mask[np.asarray(kept, int)] = True
    return mask


def octomap_store(pts: np.ndarray, resolution_m: float) -> tuple[Any, dict[str, Any]]:
    """Occupied voxels of ``pts`` (row frame, floor at z = 0) in an OcTree: (tree, memory figures).

    The tree's frame is the row frame raised by half a voxel (``z_offset_m``): OcTree voxel faces lie at
    multiples of the resolution, so the floor at z = 0 would straddle two voxel layers and take twice the
    nodes; raised, it fills one."""
    import pyoctomap

    tree = pyoctomap.OcTree(float(resolution_m))
    lift = np.array([0.0, 0.0, resolution_m / 2])
    keys = np.unique(np.floor((pts + lift) / resolution_m).astype(np.int64), axis=0)
    centres = (keys + 0.5) * resolution_m
    tree.updateNodes(np.ascontiguousarray(centres, np.float64), True, lazy_eval=True)
    tree.updateInnerOccupancy()
    out = {
        "resolution_m": resolution_m,
        "z_offset_m": resolution_m / 2,
        "leaf_nodes": int(tree.getNumLeafNodes()),
        "nodes": int(tree.size()),
        "memory_bytes": int(tree.memoryUsage()),
    }
    return tree, out


def write_octomap(tree: Any, path: Path) -> int:
    """The tree as a binary ``.bt`` (OctoMap's maximum-likelihood format); its size in bytes."""
    if not tree.writeBinary(str(path)):
        raise OSError(f"{path}: could not write the OctoMap")
    return Path(path).stat().st_size
