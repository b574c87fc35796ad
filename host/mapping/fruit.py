"""Fruit in the row's cloud: colour learnt from the scene, then geometry -> RANSAC spheres -> count, volume.

Colour: the row's points are mostly foliage (leaves, stems), so the foliage colour model is the dominant
mode of the points' CIELAB colours (mean and covariance, re-estimated on the points within it until it
settles); fruit candidates are the points far outside it (red, orange, and the paler, yellower green of
unripe fruit). No colour constant is used. Geometry: candidates are grouped by distance (DBSCAN), and each
group yields spheres by RANSAC with the radius held to the fruit bounds (23-30 mm, the seed system's
prior; fits outside a slightly wider band are rejected), refined by least squares on their inliers;
inliers are removed and the next sphere sought until too few points remain.

Each fruit records its points, residual RMS and how much of the sphere they cover (``coverage``: 1 -
|mean unit vector|; 0.5 for a full hemisphere). A fit is a fruit only with half a hemisphere's coverage
(0.5) and 60 points (a third of a hemisphere at 5 mm voxels); lesser fits are slivers: the gap between
neighbours in a truss, a leaf's curve, a mostly hidden fruit (chosen on tuning seed 3: true fruit had
coverage 0.69-0.92, false fits 0.12-0.48). Fruit are solid, so interpenetrating fits are one fruit. A fit
with a surface residual over 2.5 mm is not trustworthy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

RADIUS_BOUNDS_M = (0.023, 0.030)
SEARCH_BOUNDS_M = (0.019, 0.035)  # RANSAC hypotheses outside these are dropped at once
FREE_BOUNDS_M = (0.0215, 0.0315)  # the refined sphere's unconstrained radius must be a fruit's (+-1.5 mm)


@dataclass
class Fruit:
    centre: np.ndarray
    radius_m: float
    points: int
    rms_m: float
    coverage: float
    colour_lab: list[float]
    plant: int | None = None
    trustworthy: bool = True
    reasons: list[str] = field(default_factory=list)
    truth: dict[str, Any] | None = None

    @property
    def volume_m3(self) -> float:
        return 4.0 / 3.0 * math.pi * self.radius_m**3

    def row(self, i: int) -> dict[str, Any]:
        return {
            "fruit": i,
            "plant": self.plant,
            "x_m": round(float(self.centre[0]), 4),
            "y_m": round(float(self.centre[1]), 4),
            "z_m": round(float(self.centre[2]), 4),
            "radius_mm": round(self.radius_m * 1000, 2),
            "volume_cm3": round(self.volume_m3 * 1e6, 2),
            "points": self.points,
            "rms_mm": round(self.rms_m * 1000, 2),
            "coverage": round(self.coverage, 3),
            "L": self.colour_lab[0],
            "a": self.colour_lab[1],
            "b": self.colour_lab[2],
            "trustworthy": self.trustworthy,
            "reasons": "; ".join(self.reasons),
            "truth_id": ""
            if self.truth is None
            else self.truth["id"],  # simulated runs: the matched true fruit
        }


def lab(colours: np.ndarray) -> np.ndarray:
    import cv2

    return (
        cv2.cvtColor(colours.reshape(-1, 1, 3).astype(np.uint8), cv2.COLOR_RGB2LAB)
        .reshape(-1, 3)
        .astype(float)
    )


def foliage_model(lab_pts: np.ndarray, iterations: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """(mean, covariance) of the dominant colour mode."""
    keep = np.ones(len(lab_pts), bool)
    for _ in range(iterations):
        mean = lab_pts[keep].mean(axis=0)
        cov = np.cov(lab_pts[keep].T) + np.eye(3) * 1.0
        d2 = _mahalanobis2(lab_pts, mean, cov)
        keep = d2 < 7.8  # chi-square, 3 dof, 95 %
    return mean, cov


def _mahalanobis2(x, mean, cov):
    diff = x - mean
    return np.einsum("ij,jk,ik->i", diff, np.linalg.inv(cov), diff)


def _sphere_from(p: np.ndarray) -> tuple[np.ndarray, float] | None:
    """Sphere through 4+ points (algebraic least squares)."""
    a = np.column_stack([2 * p, np.ones(len(p))])
    b = np.sum(p * p, axis=1)
    try:
        sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    except np.linalg.LinAlgError:
        return None
    c = sol[:3]
    r2 = sol[3] + c @ c
    return (c, math.sqrt(r2)) if r2 > 0 else None


def _free_radius(p: np.ndarray, c: np.ndarray) -> float:
    """The radius the points want about centre ``c`` (mean distance)."""
    return float(np.mean(np.linalg.norm(p - c, axis=1)))


def _refine(p: np.ndarray, c: np.ndarray, r: float, steps: int = 10) -> tuple[np.ndarray, float]:
    """Geometric least squares (Gauss-Newton) of centre and radius, radius held to the fruit bounds."""
    for _ in range(steps):
        d = p - c
        dist = np.linalg.norm(d, axis=1)
        u = d / np.maximum(dist[:, None], 1e-9)
        jac = np.column_stack([-u, -np.ones(len(p))])
        res = dist - r
        step, *_ = np.linalg.lstsq(jac, -res, rcond=None)
        c = c + step[:3]
        r = float(np.clip(r + step[3], *RADIUS_BOUNDS_M))
        if np.linalg.norm(step) < 1e-6:
            break
    return c, r


def ransac_spheres(
    p: np.ndarray, rng: np.random.Generator, tol_m: float = 0.003, min_points: int = 25, iterations: int = 250
) -> list[tuple[np.ndarray, float, np.ndarray]]:
    """Spheres (centre, radius, inlier mask over ``p``) found one after another in a point group."""
    from scipy.spatial import cKDTree

    out = []
    remaining = np.arange(len(p))
    misses = 0
    while len(remaining) >= min_points and misses < 3:
        q = p[remaining]
        tree = cKDTree(q)
        best, best_in = None, None
        for _ in range(iterations):
            # a seed point and three of its neighbours: a truss holds several fruit, four points drawn
            # from the whole group would rarely lie on the same one
            near = tree.query_ball_point(q[rng.integers(len(q))], 1.6 * SEARCH_BOUNDS_M[1])
            if len(near) < 4:
                continue
            s = _sphere_from(q[rng.choice(near, 4, replace=False)])
            if s is None or not SEARCH_BOUNDS_M[0] <= s[1] <= SEARCH_BOUNDS_M[1]:
                continue
            inl = np.abs(np.linalg.norm(q - s[0], axis=1) - s[1]) < tol_m
            if best_in is None or inl.sum() > best_in.sum():
                best, best_in = s, inl
        if best is None or best_in.sum() < min_points:
            break
        c, r = _refine(q[best_in], best[0], float(np.clip(best[1], *RADIUS_BOUNDS_M)))
        inl = np.abs(np.linalg.norm(q - c, axis=1) - r) < tol_m
        if inl.sum() < min_points:
            misses += 1  # the refined sphere lost its support: try again with fresh samples
            continue
        c, r = _refine(q[inl], c, r)
        remaining_before = remaining
        remaining = remaining[~inl]
        if not FREE_BOUNDS_M[0] <= _free_radius(q[inl], c) <= FREE_BOUNDS_M[1]:
            continue  # held at a bound the points do not agree with: a leaf's curve, not a fruit
        mask = np.zeros(len(p), bool)
        mask[remaining_before[inl]] = True
        out.append((c, r, mask))
    return out


def _coverage(p: np.ndarray, c: np.ndarray) -> float:
    u = (p - c) / np.maximum(np.linalg.norm(p - c, axis=1, keepdims=True), 1e-9)
    return float(1.0 - np.linalg.norm(u.mean(axis=0)))


def find_fruit(
    pts: np.ndarray,
    colours: np.ndarray,
    rng: np.random.Generator,
    min_points: int = 60,
    min_coverage: float = 0.5,
    max_rms_m: float = 0.0025,
) -> tuple[list[Fruit], dict[str, Any]]:
    """Fruit of the row cloud (row frame, metres) and a record of the colour model."""
    import open3d as o3d

    lab_pts = lab(colours)
    mean, cov = foliage_model(lab_pts)
    candidate = _mahalanobis2(lab_pts, mean, cov) > 16.0
    info = {"foliage_lab_mean": mean.round(1).tolist(), "candidate_points": int(candidate.sum())}
    cand_pts, cand_lab = pts[candidate], lab_pts[candidate]
    if len(cand_pts) < min_points:
        return [], info
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cand_pts))
    labels = np.asarray(pcd.cluster_dbscan(eps=0.012, min_points=6))
    fruits, rejected = [], 0
    for label in range(labels.max() + 1):
        group = np.flatnonzero(labels == label)
        if len(group) < min_points // 2:
            continue
        for c, r, mask in ransac_spheres(cand_pts[group], rng, min_points=min_points // 2):
            inl = cand_pts[group][mask]
            rms = float(np.sqrt(np.mean((np.linalg.norm(inl - c, axis=1) - r) ** 2)))
            f = Fruit(
                c, r, int(mask.sum()), rms, _coverage(inl, c), cand_lab[group][mask].mean(0).round(1).tolist()
            )
            if f.coverage < min_coverage or f.points < min_points:
                rejected += 1  # a sliver of sphere: a gap between neighbours, a leaf's curve, a hidden fruit
                continue
            if f.rms_m > max_rms_m:
                f.trustworthy, f.reasons = False, [f"surface residual {1000 * f.rms_m:.1f} mm"]
            fruits.append(f)
    fruits = _merge_duplicates(fruits)
    info.update(groups=int(labels.max() + 1), rejected_fits=rejected)
    return fruits, info


def _merge_duplicates(fruits: list[Fruit], overlap: float = 0.9) -> list[Fruit]:
    """Fruit are solid: two fitted spheres that interpenetrate (centres closer than ``overlap`` x the sum of
    their radii) cannot both be fruit; keep the better supported (more points)."""
    fruits = sorted(fruits, key=lambda f: -f.points)
    kept: list[Fruit] = []
    for f in fruits:
        if all(np.linalg.norm(f.centre - k.centre) > overlap * (f.radius_m + k.radius_m) for k in kept):
            kept.append(f)
    return kept
