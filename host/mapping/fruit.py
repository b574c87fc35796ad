"""Fruit in the row's cloud: colour learnt from the scene, then geometry -> RANSAC spheres -> count, volume.

Colour: the row's points are mostly foliage (leaves, stems), so the foliage colour model is the dominant
mode of the points' CIELAB colours (mean and covariance, re-estimated on the points within it until it
settles); fruit candidates are the points far outside it (red, orange, and the paler, yellower green of
unripe fruit). No colour constant is used.

Geometry: every candidate point votes for a centre one mid-fruit radius (26.5 mm) behind it along its
outward normal (normals turned towards the vehicle's path). A sphere's votes pile up within a few mm
whatever its colour class; a leaf's or a stem's spread out, and the touching fruit of a truss (centres at
least 46 mm apart) give separate piles, so a truss splits into its fruit without any grouping of the
cloud. Each pile (a seed) gets a RANSAC sphere on all map points round it, the centre held within 12 mm
of the seed and the radius to the fruit bounds (23-30 mm, the seed system's prior), refined by least
squares; fits whose unconstrained radius disagrees with the bounds are rejected. (The earlier DBSCAN of
the candidate cloud + sequential RANSAC found 62 of 120 fruit on tuning seed 1's 20 m loop, in 370 s
under load; voting found 82 in 40 s.)

Each fruit records its points, residual RMS and how much of the sphere they cover (``coverage``: 1 -
|mean unit vector|; 0.5 for a full hemisphere). A fit under 0.3 coverage or 30 points is a sliver (a gap
between truss neighbours, a leaf's curve, a mostly hidden fruit) and is not counted; a fruit under 0.45
coverage or 80 points, or with a surface residual over 2.5 mm, is counted but not trustworthy (its radius,
hence volume, is weakly supported). Limits chosen on tuning seeds 1 and 3 (true fruit: coverage 5th
percentile 0.51, points 130). A radius held at a bound (23 or 30 mm) was not fixed by the points: the
fruit is counted, its volume not vouched for. Fruit are solid, so fits whose centres are closer than 0.8 x
the sum of their radii are one fruit; fits that interpenetrate less are truss neighbours, both counted,
neither's radius trusted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from host.mapping import fruit_colour_edge, fruit_misses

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
    lab_cov: np.ndarray | None = field(default=None, repr=False)  # its map points' CIELAB covariance
    tsdf_radius_m: float | None = None  # the fused map's radius, when the keyframes' depth replaced it
    depth_fit: dict[str, Any] | None = None  # the keyframe-depth fit's record (host.mapping.fruit_depth)
    outline_radius_m: float | None = None  # the colour outlines' radius (host.mapping.fruit_outline)
    found_by: str = "seed"  # "leftover": recovered from the fruit-coloured points left (fruit_misses)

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
            "found_by": self.found_by,
            **self._depth_columns(),
        }

    def _depth_columns(self) -> dict[str, Any]:
        """The fused map's radius and the keyframe-depth fit's support (empty: the map's radius stands)."""
        d = self.depth_fit or {}
        return {
            "map_radius_mm": "" if self.tsdf_radius_m is None else round(self.tsdf_radius_m * 1000, 2),
            "depth_views": d.get("views", ""),
            "depth_rays": d.get("points", ""),
            "depth_coverage": d.get("coverage", ""),
            "depth_passes": d.get("passes", ""),
            "outline_radius_mm": ""
            if self.outline_radius_m is None
            else round(self.outline_radius_m * 1000, 2),
        }


def lab(colours: np.ndarray) -> np.ndarray:
    import cv2

    return (
        cv2.cvtColor(colours.reshape(-1, 1, 3).astype(np.uint8), cv2.COLOR_RGB2LAB)
        .reshape(-1, 3)
        .astype(float)
    )


def foliage_model(lab_pts: np.ndarray, iterations: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """(mean, covariance) of the dominant colour mode: started from the half of the points nearest the
    median colour (the mean of everything lies between foliage and fruit and could settle on the fruit)."""
    dist = np.linalg.norm(lab_pts - np.median(lab_pts, axis=0), axis=1)
    keep = dist <= np.median(dist)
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


def _coverage(p: np.ndarray, c: np.ndarray) -> float:
    u = (p - c) / np.maximum(np.linalg.norm(p - c, axis=1, keepdims=True), 1e-9)
    return float(1.0 - np.linalg.norm(u.mean(axis=0)))


def _outward_normals(pts: np.ndarray, cam_positions: np.ndarray) -> np.ndarray:
    """Unit normals of the cloud (12 neighbours), each turned towards the nearest camera position: the
    side of a surface the vehicle saw is its outside."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(12))
    n = np.asarray(pcd.normals).copy()
    _, near = cKDTree(cam_positions).query(pts)
    n[np.einsum("ij,ij->i", n, cam_positions[near] - pts) < 0] *= -1
    return n


def centre_seeds(
    pts: np.ndarray, normals: np.ndarray, min_votes: int = 15, eps_m: float = 0.004
) -> list[tuple[np.ndarray, int]]:
    """Fruit centre hypotheses: every candidate point votes for the centre one mid-fruit radius behind it
    along its inward normal; a sphere's votes pile up within a few mm, a leaf's or a stem's spread out.
    Touching fruit of a truss (centres >= 46 mm apart) give separate piles. (centre, votes) per pile."""
    import open3d as o3d

    votes = pts - np.mean(RADIUS_BOUNDS_M) * normals
    labels = np.asarray(
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(votes)).cluster_dbscan(eps=eps_m, min_points=8)
    )
    out = []
    for k in range(labels.max() + 1):
        pile = labels == k
        if pile.sum() >= min_votes:
            out.append((votes[pile].mean(axis=0), int(pile.sum())))
    return out


def fit_at_seed(
    q: np.ndarray, seed: np.ndarray, rng: np.random.Generator, tol_m: float = 0.003, reach_m: float = 0.012,
    iterations: int = 60,
) -> tuple[np.ndarray, float, np.ndarray] | None:  # fmt: skip
    """RANSAC sphere of the points ``q`` round one seed: hypotheses within the search radii and with the
    centre within ``reach_m`` of the seed, refined by least squares (radius held to the fruit bounds)."""
    best, best_in = None, None
    for _ in range(iterations):
        s = _sphere_from(q[rng.choice(len(q), 4, replace=False)])
        if s is None or not SEARCH_BOUNDS_M[0] <= s[1] <= SEARCH_BOUNDS_M[1]:
            continue
        if np.linalg.norm(s[0] - seed) > reach_m:
            continue
        inl = np.abs(np.linalg.norm(q - s[0], axis=1) - s[1]) < tol_m
        if best_in is None or inl.sum() > best_in.sum():
            best, best_in = s, inl
    if best is None or best_in.sum() < 8:
        return None
    c, r = _refine(q[best_in], best[0], float(np.clip(best[1], *RADIUS_BOUNDS_M)))
    inl = np.abs(np.linalg.norm(q - c, axis=1) - r) < tol_m
    if inl.sum() < 8:
        return None
    c, r = _refine(q[inl], c, r)
    return c, r, np.abs(np.linalg.norm(q - c, axis=1) - r) < tol_m


def _judge(f: Fruit, free_radius: float, opt: dict[str, float]) -> str | None:
    """Why a fit is no fruit (None: it is one); marks weak fruit not trustworthy with the reason."""
    if f.points < opt["min_points"] or f.coverage < opt["min_coverage"]:
        return "sliver"  # a gap between truss neighbours, a leaf's curve, a fruit mostly hidden
    if not FREE_BOUNDS_M[0] <= free_radius <= FREE_BOUNDS_M[1]:
        return "radius"  # held at a bound the points do not agree with: not a fruit-sized sphere
    if min(abs(f.radius_m - b) for b in RADIUS_BOUNDS_M) < 2e-4:
        f.trustworthy = False
        f.reasons.append(f"radius held at the {1000 * f.radius_m:.0f} mm bound: the points did not fix it")
    if f.rms_m > opt["max_rms_m"]:
        f.trustworthy = False
        f.reasons.append(f"surface residual {1000 * f.rms_m:.1f} mm")
    if f.coverage < opt["trusted_coverage"]:
        f.trustworthy = False
        f.reasons.append(f"only {f.coverage:.2f} of the sphere seen (a hemisphere is 0.5)")
    if f.points < opt["trusted_points"]:
        f.trustworthy = False
        f.reasons.append(f"fitted on {f.points} points")
    return None


FIT_LIMITS = {  # chosen on tuning seeds 1 and 3 (true fruit: coverage p5 0.51, points p5 130)
    "min_points": 30, "min_coverage": 0.3, "max_rms_m": 0.0025, "trusted_coverage": 0.45, "trusted_points": 80,
}  # fmt: skip


def find_fruit(
    pts: np.ndarray, colours: np.ndarray, rng: np.random.Generator, cam_positions: np.ndarray,
    limits: dict[str, float] | None = None,
) -> tuple[list[Fruit], dict[str, Any]]:  # fmt: skip
    """Fruit of the row cloud (row frame, metres; ``cam_positions`` the path in the same frame) and a
    record of the colour model and the fits."""
    from scipy.spatial import cKDTree

    opt = FIT_LIMITS | (limits or {})
    lab_pts = lab(colours)
    mean, cov = foliage_model(lab_pts)
    candidate = _mahalanobis2(lab_pts, mean, cov) > 16.0
    info: dict[str, Any] = {
        "foliage_lab_mean": mean.round(1).tolist(),
        "foliage_lab_cov": cov.round(2).tolist(),
        "candidate_points": int(candidate.sum()),
    }
    if candidate.sum() < opt["min_points"]:
        return [], info | {"seeds": 0, "rejected_fits": 0, "rejected": {}}
    normals = _outward_normals(pts, cam_positions)
    seeds = centre_seeds(pts[candidate], normals[candidate])
    tree = cKDTree(pts)
    fruits, rejected = [], {"sliver": 0, "radius": 0, "no_fit": 0}
    for seed, _votes in seeds:
        f, why = fit_fruit(pts, lab_pts, tree, seed, rng, opt)
        if f is None:
            rejected[why] += 1
            continue
        fruits.append(f)
    fits = fruits
    fruits = _merge_duplicates(fits)
    info["merged_or_wedged"] = len(fits) - len(fruits)
    merged = fruit_misses.merged_apart(fits, fruits)
    explained = _explained(pts[candidate], fruits)  # before recovery: what the seeded fits left
    recovered, record = fruit_misses.recover(pts, lab_pts, np.flatnonzero(candidate), fruits, rng, opt)
    fruits += recovered
    still, after = fruit_misses.probable_misses(pts[candidate], fruits)
    record["candidates_explained"] = explained
    record["uncounted_points_after"] = after["uncounted_points"]
    info.update(seeds=len(seeds), rejected_fits=rejected["sliver"] + rejected["radius"], rejected=rejected,
                candidates_explained=explained, recovered_fruit=len(recovered),
                count_check=fruit_misses.count_check(len(fruits), record, still, merged,
                                                     fruit_colour_edge.colour_edge(pts, candidate, fruits)))  # fmt: skip
    return fruits, info


def fit_fruit(
    pts: np.ndarray, lab_pts: np.ndarray, tree, seed: np.ndarray, rng: np.random.Generator, opt: dict[str, float]
) -> tuple[Fruit | None, str | None]:  # fmt: skip
    """The fruit fitted round one centre hypothesis and judged (:func:`_judge`), or (None, why not)."""
    idx = np.asarray(tree.query_ball_point(seed, RADIUS_BOUNDS_M[1] + 0.006), int)
    fit = fit_at_seed(pts[idx], seed, rng) if len(idx) >= opt["min_points"] else None
    if fit is None or fit[2].sum() < 8:  # the last refinement can leave the inliers behind
        return None, "no_fit"
    c, r, inl = fit
    q = pts[idx[inl]]
    rms = float(np.sqrt(np.mean((np.linalg.norm(q - c, axis=1) - r) ** 2)))
    f_lab = lab_pts[idx[inl]]
    f = Fruit(c, r, int(inl.sum()), rms, _coverage(q, c), f_lab.mean(0).round(1).tolist(),
              lab_cov=np.cov(f_lab.T) + np.eye(3))  # fmt: skip
    why = _judge(f, _free_radius(q, c), opt)
    return (None, why) if why else (f, None)


def _explained(cand: np.ndarray, fruits: list[Fruit], margin_m: float = 0.006) -> float:
    """Share of the fruit-coloured points that lie on a counted fruit: what is left are fruit not counted
    (or other off-foliage colour: strings, calyxes, floor debris), the count's own evidence of misses."""
    if not len(cand):
        return 1.0
    if not fruits:
        return 0.0
    from scipy.spatial import cKDTree

    centres = np.array([f.centre for f in fruits])
    radii = np.array([f.radius_m for f in fruits])
    d, k = cKDTree(centres).query(cand)
    return round(float(np.mean(d < radii[k] + margin_m)), 4)


def _merge_duplicates(fruits: list[Fruit], same: float = fruit_misses.SAME_FRUIT) -> list[Fruit]:
    """Fruit are solid: of two fitted spheres whose centres are closer than ``same`` x the sum of their
    radii, the better supported (more points) is kept and the other is the same fruit from a second seed.
    Truss neighbours touch (centres >= r1 + r2 apart) and the fits are +-2 mm in radius (tuning seeds 1
    and 3), so two fits may interpenetrate by a few mm and still be two fruit: they are kept, neither's
    radius trusted. (At 0.9 x the sum, 20 of the 27 fruit missed on tuning seed 1 were neighbours dropped
    that way; at 0.8 the count rose from 93 to 100 of 120 with no false fit.) A fit that enters two or
    more kept fruit is wedged into their gap (see :func:`_drop_wedged`)."""
    fruits = sorted(fruits, key=lambda f: -f.points)
    kept: list[Fruit] = []
    for f in fruits:
        if all(np.linalg.norm(f.centre - k.centre) / (f.radius_m + k.radius_m) >= same for k in kept):
            kept.append(f)
    kept = _drop_wedged(kept)
    for i, f in enumerate(kept):
        for k in kept[i + 1 :]:
            if np.linalg.norm(f.centre - k.centre) / (f.radius_m + k.radius_m) < 1.0:
                for a, b in ((f, k), (k, f)):
                    a.trustworthy = False
                    a.reasons.append(
                        f"interpenetrates the fit at {np.round(b.centre, 3).tolist()}: radius uncertain"
                    )
    return kept


def _drop_wedged(fruits: list[Fruit]) -> list[Fruit]:
    """Drop fits that enter two or more other fits (least supported first): a sphere wedged into the gap
    between counted fruit, fitted across their facing caps, is no fruit of its own. (With the simulated
    fruit made solid: on tuning seed 1, over two RANSAC draws, 3 of the 5 false fits were wedged and no
    true fruit was; report seed 12 had one true and one false wedged fit over the same two draws.)"""
    kept = list(fruits)
    for f in sorted(fruits, key=lambda f: f.points):
        others = [k for k in kept if k is not f]
        if sum(np.linalg.norm(f.centre - k.centre) / (f.radius_m + k.radius_m) < 1.0 for k in others) >= 2:
            kept = others
    return kept
