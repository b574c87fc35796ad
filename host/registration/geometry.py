"""Rigid-alignment building blocks: candidate transforms (pin-guided, principal axes, FPFH + RANSAC),
point-to-plane and coloured ICP, and the fit measures (inlier RMSE, fitness, one-way Chamfer)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import structlog
from scipy.spatial import cKDTree

log = structlog.get_logger("phenorig.registration")


def _o3d():
    import open3d as o3d

    return o3d


def cloud(points: np.ndarray, colors: np.ndarray | None, voxel: float):
    o3d = _o3d()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float)))
    if colors is not None:
        pc.colors = o3d.utility.Vector3dVector(np.asarray(colors, float) / 255.0)
    if voxel > 0:
        pc = pc.voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * max(voxel, 0.001), max_nn=30))
    return pc


def rotation_about(axis: np.ndarray, deg: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    a = math.radians(deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * k + (1 - math.cos(a)) * (k @ k)


def align_vectors(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation taking unit vector a onto unit vector b."""
    v, c = np.cross(a, b), float(a @ b)
    if c < -0.999999:  # opposite: any perpendicular axis
        perp = np.cross(a, [1.0, 0, 0]) if abs(a[0]) < 0.9 else np.cross(a, [0, 1.0, 0])
        return rotation_about(perp, 180.0)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def rigid(rot: np.ndarray, t: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rot, t
    return out


def pin_candidates(src_pin: Any, dst_pin: Any, step_deg: float) -> list[tuple[str, np.ndarray]]:
    """Transforms putting the source pin on the target pin (normals aligned), one per angle about it."""
    base = align_vectors(src_pin.normal, dst_pin.normal)
    out = []
    for k in range(int(round(360.0 / step_deg))):
        rot = rotation_about(dst_pin.normal, k * step_deg) @ base
        out.append((f"pin+{k * step_deg:g}deg", rigid(rot, dst_pin.centre - rot @ src_pin.centre)))
    return out


def principal(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - c, full_matrices=False)
    if np.linalg.det(vt) < 0:
        vt[2] = -vt[2]
    return c, vt


def geometric_candidates(src, dst, voxel: float) -> list[tuple[str, np.ndarray]]:
    """Global candidates without a pin: principal axes (four proper flips) and FPFH + RANSAC."""
    o3d = _o3d()
    s_pts, d_pts = np.asarray(src.points), np.asarray(dst.points)
    cs, vs = principal(s_pts)
    cd, vd = principal(d_pts)
    out = []
    for flips in ((1, 1, 1), (-1, -1, 1), (-1, 1, -1), (1, -1, -1)):
        rot = vd.T @ np.diag(flips) @ vs
        out.append((f"axes{flips}", rigid(rot, cd - rot @ cs)))
    radius = 5 * max(voxel, 0.001)
    src, dst = src.voxel_down_sample(2 * voxel), dst.voxel_down_sample(2 * voxel)
    for pc in (src, dst):
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
    feats = [
        o3d.pipelines.registration.compute_fpfh_feature(
            pc, o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=100)
        )
        for pc in (src, dst)
    ]
    result = o3d.pipelines.registration.registration_ransac_based_on_feature_matching(
        src,
        dst,
        feats[0],
        feats[1],
        True,
        1.5 * radius,
        o3d.pipelines.registration.TransformationEstimationPointToPoint(False),
        3,
        [o3d.pipelines.registration.CorrespondenceCheckerBasedOnDistance(1.5 * radius)],
        o3d.pipelines.registration.RANSACConvergenceCriteria(4000, 0.999),
    )
    out.append(("fpfh-ransac", np.asarray(result.transformation)))
    return out


def dense_fit(
    src_points: np.ndarray, dst_points: np.ndarray, t: np.ndarray, distance: float
) -> tuple[float, float]:
    """(fitness, inlier RMSE) against the full-density twin (a down-sampled twin adds its spacing)."""
    moved = src_points @ t[:3, :3].T + t[:3, 3]
    d, _ = cKDTree(dst_points).query(moved, distance_upper_bound=distance)
    ok = np.isfinite(d)
    return float(ok.mean()), float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else math.inf


def refine(src, dst, init: np.ndarray, distance: float, iterations: int = 30, scales=(4.0, 2.0, 1.0)):
    o3d = _o3d()
    # coarse-to-fine: a candidate may start several mm off
    t = init
    for scale in scales:
        r = o3d.pipelines.registration.registration_icp(
            src,
            dst,
            distance * scale,
            t,
            o3d.pipelines.registration.TransformationEstimationPointToPlane(),
            o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iterations),
        )
        t = np.asarray(r.transformation)
    return t, r.fitness, r.inlier_rmse


def one_way_chamfer(src_points: np.ndarray, dst_points: np.ndarray, transform: np.ndarray) -> float:
    moved = src_points @ transform[:3, :3].T + transform[:3, 3]
    d, _ = cKDTree(dst_points).query(moved)
    return float(d.mean())


def signal_cloud(pc, signal: np.ndarray):
    """A copy of ``pc`` coloured by a skin signal (:func:`host.registration.evidence.skin_signal`, one
    grey level per point: 0.5 + 0.15 x the scales' mean, clipped to 0..1). Coloured ICP on it follows
    the skin's own pattern; on the raw colours it also follows the shading of the belt's lamps, which
    the twin's albedo does not have (a tuber lit from one side pulled 1-2 deg off on the bench)."""
    o3d = _o3d()
    grey = np.clip(0.5 + 0.15 * np.asarray(signal, float).reshape(len(signal), -1).mean(axis=1), 0.0, 1.0)
    out = o3d.geometry.PointCloud(pc)
    out.colors = o3d.utility.Vector3dVector(np.repeat(grey[:, None], 3, axis=1))
    return out


def colour_icp(
    src,
    dst,
    t: np.ndarray,
    distance: float,
    lambda_geometric: float,
    iterations: int = 30,
    refit: bool = False,
) -> np.ndarray:
    """Open3D's coloured ICP from ``t`` (``refit``: its translation refitted on the surface, see
    :func:`refit_translation`); kept only if the geometric fit does not get worse."""
    o3d = _o3d()
    try:
        r = o3d.pipelines.registration.registration_colored_icp(
            src,
            dst,
            distance,
            t,
            o3d.pipelines.registration.TransformationEstimationForColoredICP(
                lambda_geometric=lambda_geometric
            ),
            o3d.pipelines.registration.ICPConvergenceCriteria(
                relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=iterations
            ),
        )
    except RuntimeError as exc:  # too few colour correspondences: keep the geometric result
        log.warning("coloured ICP failed; geometric ICP kept", error=str(exc))
        return t
    new = np.asarray(r.transformation)
    if refit:
        new = refit_translation(src, dst, new, distance)
    # colour may pull along a smooth surface, never away from it: keep it only if geometry still agrees
    if evaluate(src, dst, new, distance)[1] <= 1.1 * evaluate(src, dst, t, distance)[1]:
        return new
    return t


def midpoint(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The transform halfway between two: rotation on the geodesic between theirs, mean translation."""
    from scipy.spatial.transform import Rotation

    half = Rotation.from_matrix(b[:3, :3] @ a[:3, :3].T).as_rotvec() / 2
    return rigid(Rotation.from_rotvec(half).as_matrix() @ a[:3, :3], (a[:3, 3] + b[:3, 3]) / 2)


def refit_translation(src, dst, t: np.ndarray, distance: float, iterations: int = 10) -> np.ndarray:
    """``t`` with its rotation kept and its translation refitted by point-to-plane least squares: the
    skin fixes the turn, the surface fixes the position (coloured ICP weighs a grey-level difference
    against metres, so its colour term dominates whatever the weighting and lets the view float up
    to ~1 mm off the surface)."""
    src_pts = np.asarray(src.points)
    dst_pts, normals = np.asarray(dst.points), np.asarray(dst.normals)
    tree = cKDTree(dst_pts)
    out = t.copy()
    for _ in range(iterations):
        moved = src_pts @ out[:3, :3].T + out[:3, 3]
        d, j = tree.query(moved, distance_upper_bound=distance, workers=-1)
        ok = np.isfinite(d)
        if ok.sum() < 50:
            return t
        n = normals[j[ok]]
        r = np.einsum("ij,ij->i", dst_pts[j[ok]] - moved[ok], n)
        step, *_ = np.linalg.lstsq(n, r, rcond=None)
        out[:3, 3] += step
        if np.linalg.norm(step) < 1e-6:
            break
    return out


def evaluate(src, dst, t: np.ndarray, distance: float) -> tuple[float, float]:
    o3d = _o3d()
    r = o3d.pipelines.registration.evaluate_registration(src, dst, distance, t)
    return float(r.fitness), float(r.inlier_rmse)


def rotation_deg(a: np.ndarray, b: np.ndarray) -> float:
    r = a[:3, :3] @ b[:3, :3].T
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))


def rotation_error_deg(estimate: np.ndarray, truth: np.ndarray) -> float:
    return rotation_deg(estimate, truth)
