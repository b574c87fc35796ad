"""Registration of a partial RGB-D tuber cloud to its complete multi-view (SfM) twin, with no manual step.

With a push-pin in both clouds (the 3DPotatoTwin protocol): the pin head is found in each cloud as the
compact group of points whose chroma is far from the tuber's own skin (learnt per cloud, no colour
constants); the pins' centres and outward surface normals fix the alignment up to a rotation about the
pin normal. That rotation is searched (every ``step_deg``): each candidate is refined by point-to-plane
ICP and scored by its trimmed RMSE and overlap; the best candidate wins and is refined by Open3D's
coloured ICP (``lambda_geometric`` weights geometry against colour). The gap to the runner-up is kept:
two candidates that fit equally well are an ambiguity, reported as such.

Without a pin (or when one cloud shows none), candidates come from global registration on geometry
(FPFH features + RANSAC) and from the principal axes of both clouds (four proper sign flips); the result
is flagged ``certainty: "low"``.

Outputs (``RegistrationResult.to_dict``): the 4x4 transform taking the partial cloud onto the twin,
inlier RMSE, one-way Chamfer distance (mean distance of the partial cloud's points to the twin), the
candidates and their scores, ``trustworthy`` and ``quality``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import structlog
from scipy.spatial import cKDTree

from agent.errors import ReconstructionError

log = structlog.get_logger("phenorig.registration")


@dataclass(frozen=True)
class RegistrationOptions:
    step_deg: float = 10.0
    icp_distance_m: float = 0.003
    colour_icp: bool = True
    lambda_geometric: float = 0.5
    voxel_m: float = 0.001
    pin_cluster_m: float = 0.008
    max_rmse_m: float = 0.0015
    min_fitness: float = 0.8
    min_margin: float = 0.1


@dataclass
class Pin:
    centre: np.ndarray
    normal: np.ndarray
    points: int


@dataclass
class RegistrationResult:
    transform: np.ndarray
    rmse_m: float
    chamfer_m: float
    fitness: float
    pin_used: bool
    certainty: str
    candidates: list[dict[str, Any]]
    chosen: int
    trustworthy: bool
    quality: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "transform": self.transform.round(9).tolist(),
            "rmse_mm": round(self.rmse_m * 1000, 4),
            "chamfer_one_way_mm": round(self.chamfer_m * 1000, 4),
            "fitness": round(self.fitness, 4),
            "pin_used": self.pin_used,
            "certainty": self.certainty,
            "chosen_candidate": self.chosen,
            "candidates": self.candidates,
            "trustworthy": self.trustworthy,
            "quality": self.quality,
        }

    def write(self, path: Path) -> Path:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))
        return Path(path)


def _o3d():
    import open3d as o3d

    return o3d


def _cloud(points: np.ndarray, colors: np.ndarray | None, voxel: float):
    o3d = _o3d()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float)))
    if colors is not None:
        pc.colors = o3d.utility.Vector3dVector(np.asarray(colors, float) / 255.0)
    if voxel > 0:
        pc = pc.voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * max(voxel, 0.001), max_nn=30))
    return pc


PIN_HEAD_M = (0.006, 0.02)  # bounding-box diagonal of a push-pin head as seen: 11 mm across, 4 mm high
PIN_PROUD_M = 0.0012  # its top stands out of the skin around it (4 mm; ~2 mm left after denoising)


def find_pin(points: np.ndarray, colors: np.ndarray, cluster_m: float = 0.008) -> Pin | None:
    """The pin head: a compact group of chroma outliers (relative to this cloud's own skin) the size of an
    11 mm head that stands out of the skin around it; soil patches are larger, flat on the skin and
    duller, lone odd points smaller. None if there is none."""
    from host.cloud import euclidean_clusters
    from host.conveyor.measure import colour_outliers

    odd = colour_outliers(colors, k=3.5, floor=8.0)
    if odd.sum() < 15:
        return None
    p = points[odd]
    labels = euclidean_clusters(p, 0.0015, min_size=15)
    skin = points[~odd]
    best, best_n = None, 0
    for k in range(labels.max() + 1):
        group = p[labels == k]
        extent = float(np.linalg.norm(group.max(axis=0) - group.min(axis=0)))
        if not PIN_HEAD_M[0] <= extent <= PIN_HEAD_M[1] or len(group) <= best_n:
            continue
        centre = group.mean(axis=0)
        around = skin[np.linalg.norm(skin - centre, axis=1) < 2 * cluster_m]
        if len(around) < 20:
            continue
        mid = around.mean(axis=0)
        _, _, vt = np.linalg.svd(around - mid, full_matrices=False)
        normal = vt[2] if vt[2] @ (centre - points.mean(axis=0)) >= 0 else -vt[2]  # outward
        # a pin head stands proud of the skin around it (~4 mm); soil and blemishes lie on it
        if float(np.max((group - mid) @ normal)) >= PIN_PROUD_M:
            best, best_n = (centre, normal), len(group)
    if best is None:
        return None
    return Pin(best[0], best[1] / np.linalg.norm(best[1]), best_n)


def _rotation_about(axis: np.ndarray, deg: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    a = math.radians(deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * k + (1 - math.cos(a)) * (k @ k)


def _align_vectors(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation taking unit vector a onto unit vector b."""
    v, c = np.cross(a, b), float(a @ b)
    if c < -0.999999:  # opposite: any perpendicular axis
        perp = np.cross(a, [1.0, 0, 0]) if abs(a[0]) < 0.9 else np.cross(a, [0, 1.0, 0])
        return _rotation_about(perp, 180.0)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def _rigid(rot: np.ndarray, t: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rot, t
    return out


def pin_candidates(src_pin: Pin, dst_pin: Pin, step_deg: float) -> list[tuple[str, np.ndarray]]:
    """Transforms putting the source pin on the target pin (normals aligned), one per angle about it."""
    base = _align_vectors(src_pin.normal, dst_pin.normal)
    out = []
    for k in range(int(round(360.0 / step_deg))):
        rot = _rotation_about(dst_pin.normal, k * step_deg) @ base
        out.append((f"pin+{k * step_deg:g}deg", _rigid(rot, dst_pin.centre - rot @ src_pin.centre)))
    return out


def _principal(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - c, full_matrices=False)
    if np.linalg.det(vt) < 0:
        vt[2] = -vt[2]
    return c, vt


def geometric_candidates(src, dst, voxel: float) -> list[tuple[str, np.ndarray]]:
    """Global candidates without a pin: principal axes (four proper flips) and FPFH + RANSAC."""
    o3d = _o3d()
    s_pts, d_pts = np.asarray(src.points), np.asarray(dst.points)
    cs, vs = _principal(s_pts)
    cd, vd = _principal(d_pts)
    out = []
    for flips in ((1, 1, 1), (-1, -1, 1), (-1, 1, -1), (1, -1, -1)):
        rot = vd.T @ np.diag(flips) @ vs
        out.append((f"axes{flips}", _rigid(rot, cd - rot @ cs)))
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


def _texture(pc) -> np.ndarray:
    """Skin texture per point: grey level minus its 3 mm neighbourhood's mean (a high-pass that keeps the
    lenticels and blotches, drops the shading, which differs between a lit belt view and a twin)."""
    grey = np.asarray(pc.colors) @ np.array([0.299, 0.587, 0.114])
    pts = np.asarray(pc.points)
    _, idx = cKDTree(pts).query(pts, k=min(24, len(pts)))
    hp = grey - grey[idx].mean(axis=1)
    return (hp - hp.mean()) / (hp.std() + 1e-9)


def _texture_agreement(src, src_tex: np.ndarray, dst_tree, dst_tex: np.ndarray, t: np.ndarray) -> float:
    """Correlation of the skin texture of the partial cloud with the twin's under a transform."""
    pts = np.asarray(src.points) @ t[:3, :3].T + t[:3, 3]
    d, idx = dst_tree.query(pts, distance_upper_bound=0.002)
    ok = np.isfinite(d)
    if ok.sum() < 50:
        return -1.0
    return float(np.corrcoef(src_tex[ok], dst_tex[idx[ok]])[0, 1])


def _choose(scored: list[dict[str, Any]]) -> int:
    """Among the candidates that fit the shape (overlap within 5 % and RMSE within 30 % of the best),
    the one whose skin texture agrees best: on a near-ellipsoid several rotations fit the shape alike,
    and it is the skin that tells them apart (what a person picks in the published workflow)."""
    best_fit = max(c["fitness"] for c in scored)
    fitting = [k for k, c in enumerate(scored) if c["fitness"] >= best_fit - 0.05]
    best_rmse = min(scored[k]["rmse_mm"] for k in fitting)
    fitting = [k for k in fitting if scored[k]["rmse_mm"] <= 1.3 * best_rmse]
    return max(fitting, key=lambda k: scored[k]["texture"])


def _dense_fit(
    src_points: np.ndarray, dst_points: np.ndarray, t: np.ndarray, distance: float
) -> tuple[float, float]:
    """(fitness, inlier RMSE) against the full-density twin (a down-sampled twin adds its spacing)."""
    moved = src_points @ t[:3, :3].T + t[:3, 3]
    d, _ = cKDTree(dst_points).query(moved, distance_upper_bound=distance)
    ok = np.isfinite(d)
    return float(ok.mean()), float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else math.inf


def _refine(src, dst, init: np.ndarray, distance: float, iterations: int = 30, scales=(4.0, 2.0, 1.0)):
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


def register(
    src_points: np.ndarray,
    src_colors: np.ndarray,
    dst_points: np.ndarray,
    dst_colors: np.ndarray,
    options: RegistrationOptions = RegistrationOptions(),
) -> RegistrationResult:
    """Register the partial cloud (src) onto the twin (dst); see the module docstring."""
    for name, pts in (("partial cloud", src_points), ("twin", dst_points)):
        if len(pts) < 100 or not np.isfinite(pts).all():
            raise ReconstructionError(f"registration: the {name} needs >= 100 finite points, has {len(pts)}")
    o = options
    src = _cloud(src_points, src_colors, o.voxel_m)
    dst = _cloud(dst_points, dst_colors, o.voxel_m)
    src_pin, dst_pin = (
        find_pin(src_points, src_colors, o.pin_cluster_m),
        find_pin(dst_points, dst_colors, o.pin_cluster_m),
    )
    pin_used = src_pin is not None and dst_pin is not None
    cands = (
        pin_candidates(src_pin, dst_pin, o.step_deg)
        if pin_used
        else geometric_candidates(src, dst, o.voxel_m)
    )
    coarse_src, coarse_dst = src.voxel_down_sample(2 * o.voxel_m), dst.voxel_down_sample(2 * o.voxel_m)
    src_tex, dst_tex = _texture(src), _texture(dst)
    dst_tree = cKDTree(np.asarray(dst.points))
    scored = []
    for name, init in cands:
        t, fitness, rmse = _refine(
            coarse_src, coarse_dst, init, o.icp_distance_m, iterations=10, scales=(4.0, 1.5)
        )
        texture = _texture_agreement(src, src_tex, dst_tree, dst_tex, t)
        scored.append(
            {
                "name": name,
                "fitness": round(fitness, 4),
                "rmse_mm": round(rmse * 1000, 4),
                "texture": round(texture, 4),
                "transform": t,
            }
        )
    best = _choose(scored)
    t = scored[best]["transform"]
    t, fitness, rmse = _refine(src, dst, t, o.icp_distance_m)
    if o.colour_icp:
        t = _colour_icp(src, dst, t, o)
    fitness, rmse = _dense_fit(np.asarray(src.points), dst_points, t, o.icp_distance_m)
    chamfer = one_way_chamfer(np.asarray(src.points), dst_points, t)
    rivals = [
        c["texture"]
        for k, c in enumerate(scored)
        if k != best
        and _rotation_deg(c["transform"], t) > 2 * o.step_deg
        and c["fitness"] > 0.9 * scored[best]["fitness"]
    ]
    margin = (scored[best]["texture"] - max(rivals)) if rivals else 1.0
    quality = {
        "rmse_mm": {
            "ok": rmse <= o.max_rmse_m,
            "value": round(rmse * 1000, 4),
            "limit": f"<= {o.max_rmse_m * 1000:g} mm",
        },
        "fitness": {
            "ok": fitness >= o.min_fitness,
            "value": round(fitness, 4),
            "limit": f">= {o.min_fitness}",
        },
        "candidate_margin": {
            "ok": margin >= o.min_margin,
            "value": round(margin, 3),
            "limit": f"skin texture agrees >= {o.min_margin} better than any other fitting rotation",
        },
        "pin": {
            "ok": pin_used,
            "value": {"partial": src_pin is not None, "twin": dst_pin is not None},
            "limit": "a pin in both clouds (else global registration, less certain)",
        },
    }
    for c in scored:
        c.pop("transform")
    trustworthy = all(q["ok"] for q in quality.values())
    result = RegistrationResult(
        t, rmse, chamfer, fitness, pin_used, "high" if pin_used else "low", scored, best, trustworthy, quality
    )
    log.info(
        "registered",
        step="registration",
        pin=pin_used,
        rmse_mm=round(rmse * 1000, 3),
        chosen=scored[best]["name"],
    )
    return result


def _colour_icp(src, dst, t: np.ndarray, o: RegistrationOptions) -> np.ndarray:
    o3d = _o3d()
    try:
        r = o3d.pipelines.registration.registration_colored_icp(
            src,
            dst,
            o.icp_distance_m,
            t,
            o3d.pipelines.registration.TransformationEstimationForColoredICP(
                lambda_geometric=o.lambda_geometric
            ),
            o3d.pipelines.registration.ICPConvergenceCriteria(
                relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=30
            ),
        )
    except RuntimeError as exc:  # too few colour correspondences: keep the geometric result
        log.warning("coloured ICP failed; geometric ICP kept", error=str(exc))
        return t
    new = np.asarray(r.transformation)
    # colour may pull along a smooth surface, never away from it: keep it only if geometry still agrees
    if _evaluate(src, dst, new, o.icp_distance_m)[1] <= 1.1 * _evaluate(src, dst, t, o.icp_distance_m)[1]:
        return new
    return t


def _evaluate(src, dst, t: np.ndarray, distance: float) -> tuple[float, float]:
    o3d = _o3d()
    r = o3d.pipelines.registration.evaluate_registration(src, dst, distance, t)
    return float(r.fitness), float(r.inlier_rmse)


def _rotation_deg(a: np.ndarray, b: np.ndarray) -> float:
    r = a[:3, :3] @ b[:3, :3].T
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))


def rotation_error_deg(estimate: np.ndarray, truth: np.ndarray) -> float:
    return _rotation_deg(estimate, truth)
