"""Fruit radius from the keyframes' own depth: the rays of every keyframe that sees a fruit, one sphere.

The fused map (5 mm TSDF) places a fruit well but scatters its radius by ~1.5 mm (a 10-voxel sphere's
zero crossing), i.e. ~16 % in volume. The keyframes hold the measurements themselves: for each fruit found
on the map, every keyframe that sees it (centre in front, inside the image, within the map's depth range)
gives the pixels of its projected disc whose colour is the fruit's (closer, in CIELAB Mahalanobis
distance, to the fruit's own colours on the map than to the foliage's: a leaf in front of it is left out)
and whose range lies near the map's sphere. These rays are fitted by one sphere in the *sensor's* terms:
each pixel's residual is its measured range minus the range at which its ray meets the sphere (a stereo
camera's error is along the ray, growing with z^2, so residuals are scaled to a common depth), with
a Huber loss and grazing rays (incidence over 75 deg, where stereo depth mixes with the background) left
out. Consecutive keyframes agree to ~1.4 mm at a fruit, but the vehicle's two passes (one from each
aisle) disagree by ~11 mm (tuning seed 1, against the true poses): each pass (a run of consecutive
keyframes) gets its own translation under a loose prior (``PASS_SIGMA_M``), so the passes' offset does
not become radius. (Measured per fruit on tuning seed 1 before the simulator's fruit were made solid, matched fruit: map fit |radius error| 1.35 mm;
all views with the estimated poses 1.53 mm; one offset per view 1.38 mm; one per pass 1.09 mm; with the
true poses and no offsets 0.81 mm. A local ICP of the passes' foliage recovered the offset along the row
and up, not across it, and was dropped.)

The radius is held to the fruit bounds (23-30 mm). Its own evidence: the number of views and pixels, the
residual, the arc of the sphere the rays cover (``coverage``: 1 - |mean unit vector from the centre to the
points|; 0.5 for a hemisphere) and the spread of the radius when each view is left out in turn
(``radius_jackknife_m``: views that disagree make it large).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from host.mapping.fruit import RADIUS_BOUNDS_M
from host.mapping.fruit_outline import outline_radius
from host.mapping.fruit_radius import combine

Z_REF_M = 0.6  # residuals are scaled to the error they would have at this depth (stereo: error ~ z^2)


@dataclass
class View:
    """One keyframe's measurement of one fruit: unit rays and ranges in the camera frame."""

    keyframe: int
    rays: np.ndarray  # (n, 3)
    ranges: np.ndarray  # (n,)
    row_to_cam: np.ndarray  # 4x4

    @property
    def weights(self) -> np.ndarray:
        z = self.ranges * self.rays[:, 2]
        return (Z_REF_M / np.maximum(z, 0.05)) ** 2


@dataclass
class RayFit:
    centre: np.ndarray  # row frame
    radius_m: float
    points: int
    views: int
    rms_m: float  # robust residual scale at Z_REF_M
    coverage: float
    offsets_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    free_radius_m: float | None = None
    groups: int = 1

    def record(self) -> dict[str, Any]:
        return {
            "radius_mm": round(1000 * self.radius_m, 2),
            "points": self.points,
            "views": self.views,
            "rms_mm": round(1000 * self.rms_m, 2),
            "coverage": round(self.coverage, 3),
            "passes": self.groups,
        }


# ------------------------------------------------------------------------------------------ gathering
def colour_gate(lab_px: np.ndarray, fruit_model, foliage_model, limit: float = 16.0) -> np.ndarray:
    """Pixels whose colour is the fruit's: within ``limit`` (chi-square, 3 dof, 99.9 %) of the fruit's own
    model and nearer it than the foliage's."""
    d_fruit = _maha2(lab_px, *fruit_model)
    return (d_fruit < limit) & (d_fruit < _maha2(lab_px, *foliage_model))


def _maha2(x: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    diff = x - mean
    return np.einsum("ij,jk,ik->i", diff, np.linalg.inv(cov), diff)


def ray_sphere_range(rays: np.ndarray, c: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """Range along each unit ray to the near side of the sphere (c in the camera frame), and the cosine
    of incidence there (0 at the silhouette; negative: the ray misses)."""
    s = rays @ c
    h2 = c @ c - s * s
    q2 = r * r - h2
    q = np.sqrt(np.maximum(q2, 0.0))
    return s - q, np.where(q2 > 0, q / r, -1.0)


def pixels_of(
    kf, K: np.ndarray, row_to_cam: np.ndarray, centre: np.ndarray, radius: float, lab_img: np.ndarray,
    gate_m: float, others: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:  # fmt: skip
    """(rays, ranges, Lab) of the depth pixels in the fruit's projected disc whose range lies within
    ``gate_m`` of the sphere and nearer it than any of the ``others`` (centres (n, 3) in the row frame,
    radii): a ray that ends on a truss neighbour is the neighbour's. None when the fruit is not in the
    view."""
    c = row_to_cam[:3, :3] @ centre + row_to_cam[:3, 3]
    if c[2] < 0.15:
        return None
    h, w = kf.depth_mm.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u0, v0, rpx = fx * c[0] / c[2] + cx, fy * c[1] / c[2] + cy, fx * radius / c[2]
    reach = 1.15 * rpx + 1.0
    if not (reach <= u0 < w - reach and reach <= v0 < h - reach):
        return None  # partly outside the image: the silhouette may be cut
    us = np.arange(int(u0 - reach), int(u0 + reach) + 2)
    vs = np.arange(int(v0 - reach), int(v0 + reach) + 2)
    uu, vv = np.meshgrid(us, vs)
    inside = (uu - u0) ** 2 + (vv - v0) ** 2 <= reach**2
    uu, vv = uu[inside], vv[inside]
    z = kf.depth_mm[vv, uu].astype(float) / 1000.0
    ok = z > 0
    uu, vv, z = uu[ok], vv[ok], z[ok]
    d = np.column_stack([(uu - cx) / fx, (vv - cy) / fy, np.ones(len(z))])
    norm = np.linalg.norm(d, axis=1)
    rays, ranges = d / norm[:, None], z * norm
    expected, cos_inc = ray_sphere_range(rays, c, radius)
    near = (cos_inc > 0) & (np.abs(ranges - expected) < gate_m)
    for oc, orad in zip(*(others or ((), ())), strict=True):
        t_o, cos_o = ray_sphere_range(rays, row_to_cam[:3, :3] @ oc + row_to_cam[:3, 3], orad)
        near &= ~((cos_o > 0) & (np.abs(ranges - t_o) < np.abs(ranges - expected)))
    return rays[near], ranges[near], lab_img[vv[near], uu[near]]


def gather_views(
    fruits: list, keyframes: list, K: np.ndarray, to_row: np.ndarray, fruit_models: list, foliage_model,
    depth_max_m: float = 1.6, gate_m: float = 0.01, min_pixels: int = 12,
) -> list[list[View]]:  # fmt: skip
    """Per fruit, the views of the keyframes that see it (colour- and range-gated pixels)."""
    import cv2

    views: list[list[View]] = [[] for _ in fruits]
    if not fruits:
        return views
    centres = np.array([f.centre for f in fruits])
    others = _neighbours(fruits)
    for k, kf in enumerate(keyframes):
        row_to_cam = np.linalg.inv(to_row @ kf.pose)
        z = centres @ row_to_cam[2, :3] + row_to_cam[2, 3]
        seen = np.flatnonzero((z > 0.15) & (z < depth_max_m))
        if not len(seen):
            continue
        lab_img = cv2.cvtColor(np.ascontiguousarray(kf.color), cv2.COLOR_RGB2LAB).astype(float)
        for i in seen:
            got = pixels_of(kf, K, row_to_cam, centres[i], fruits[i].radius_m, lab_img, gate_m, others[i])
            if got is None:
                continue
            rays, ranges, lab_px = got
            keep = colour_gate(lab_px, fruit_models[i], foliage_model)
            if keep.sum() >= min_pixels:
                views[i].append(View(k, rays[keep], ranges[keep], row_to_cam))
    return views


# ---------------------------------------------------------------------------------------------- fit
def _residuals(views: list[View], c: np.ndarray, r: float, offsets: np.ndarray, group: np.ndarray,
               grazing_cos: float):  # fmt: skip
    """Stacked (residual, d residual / d [c, r], group index) of every usable ray."""
    out_e, out_j, out_v = [], [], []
    for v, view in enumerate(views):
        rot, t = view.row_to_cam[:3, :3], view.row_to_cam[:3, 3]
        cc = rot @ (c + offsets[group[v]]) + t
        s = view.rays @ cc
        h2 = cc @ cc - s * s
        q2 = r * r - h2
        use = q2 > (grazing_cos * r) ** 2
        if not use.any():
            continue
        rays, s, q = view.rays[use], s[use], np.sqrt(q2[use])
        w = view.weights[use]
        e = (view.ranges[use] - (s - q)) * w
        # d(s - q)/dcc = d + (cc - s d) / q ; residual = range - (s - q)
        dcc = -(rays + (cc[None] - s[:, None] * rays) / q[:, None])
        jac = np.column_stack([(dcc @ rot) * w[:, None], (r / q) * w])
        out_e.append(e)
        out_j.append(jac)
        out_v.append(np.full(len(e), group[v]))
    if not out_e:
        return None
    return np.concatenate(out_e), np.concatenate(out_j), np.concatenate(out_v)


def view_groups(views: list[View], max_gap: int = 3) -> np.ndarray:
    """Group index per view: runs of keyframes at most ``max_gap`` apart (one pass of the vehicle)."""
    kf = np.array([v.keyframe for v in views])
    return np.concatenate([[0], np.cumsum(np.diff(kf) > max_gap)]).astype(int) if len(kf) else kf


def fit_rays(
    views: list[View], centre: np.ndarray, radius: float, offset_sigma_m: float | None = 0.002,
    grazing_cos: float = 0.26, iterations: int = 12, bounds=RADIUS_BOUNDS_M, group: np.ndarray | None = None,
) -> RayFit | None:  # fmt: skip
    """One sphere (row-frame centre, radius held to ``bounds``) through the rays of all views, each group
    of views (``group``: index per view; default one per view) with its own translation under a Gaussian
    prior of ``offset_sigma_m`` (None: no offsets)."""
    if not views:
        return None
    group = np.arange(len(views)) if group is None else np.asarray(group, int)
    nv = int(group.max()) + 1
    c, r = np.array(centre, float), float(radius)
    offsets = np.zeros((nv, 3))
    free_r, scale = r, 0.002
    for _ in range(iterations):
        got = _residuals(views, c, r, offsets, group, grazing_cos)
        if got is None or len(got[0]) < 20:
            return None
        e, jac, vi = got
        scale = max(1.4826 * float(np.median(np.abs(e - np.median(e)))), 2e-4)
        k = 1.5 * scale
        wts = np.where(np.abs(e) <= k, 1.0, k / np.maximum(np.abs(e), 1e-12))
        n_par = 4 + (3 * nv if offset_sigma_m is not None else 0)
        a = np.zeros((n_par, n_par))
        b = np.zeros(n_par)
        jw = jac * wts[:, None]
        a[:4, :4] = jac.T @ jw
        b[:4] = -jw.T @ e
        if offset_sigma_m is not None:
            prior = (scale / np.broadcast_to(np.asarray(offset_sigma_m, float), (3,))) ** 2
            _offset_blocks(a, b, jac, jw, e, vi, nv, offsets, prior)
        step = np.linalg.solve(a + np.eye(n_par) * 1e-12, b)
        c = c + step[:3]
        free_r = r + step[3]
        r = float(np.clip(free_r, *bounds))
        if offset_sigma_m is not None:
            offsets = offsets + step[4:].reshape(nv, 3)
        if np.linalg.norm(step[:4]) < 2e-6:
            break
    pts = _points(views, offsets[group])
    return RayFit(c, r, len(e), len(views), scale, _coverage(pts, c), offsets, float(free_r), nv)


def _offset_blocks(a, b, jac, jw, e, vi, nv, offsets, prior) -> None:
    """Fill the normal equations' blocks of the per-view translations (same Jacobian as the centre's)."""
    for v in range(nv):
        m = vi == v
        sl = slice(4 + 3 * v, 7 + 3 * v)
        jv, jwv = jac[m, :3], jw[m, :3]
        a[sl, sl] = jv.T @ jwv + np.diag(prior)
        a[sl, :4] = jwv.T @ jac[m]
        a[:4, sl] = a[sl, :4].T
        b[sl] = -jwv.T @ e[m] - prior * offsets[v]


def _points(views: list[View], offsets: np.ndarray) -> np.ndarray:
    """The views' points in the row frame (each view moved by its offset)."""
    out = []
    for v, view in enumerate(views):
        cam_to_row = np.linalg.inv(view.row_to_cam)
        p = view.rays * view.ranges[:, None]
        out.append(p @ cam_to_row[:3, :3].T + cam_to_row[:3, 3] - offsets[v])
    return np.concatenate(out) if out else np.zeros((0, 3))


def _coverage(p: np.ndarray, c: np.ndarray) -> float:
    if not len(p):
        return 0.0
    u = (p - c) / np.maximum(np.linalg.norm(p - c, axis=1, keepdims=True), 1e-9)
    return float(1.0 - np.linalg.norm(u.mean(axis=0)))


# ------------------------------------------------------------------------------------ the pipeline step
MIN_VIEWS, MIN_POINTS, MIN_COVERAGE = (
    2,
    60,
    0.3,
)  # a radius from fewer rays or a thinner arc is not vouched for
PASS_SIGMA_M = 0.02  # the passes' relative offset at a fruit: ~11 mm on tuning seed 1, so nearly free


def side_of(view: View) -> bool:
    """Which side of the row (row-frame y of the camera) the view is from."""
    return bool(np.linalg.inv(view.row_to_cam)[1, 3] > 0)


def refine_radii(
    fruits: list, keyframes: list, K: np.ndarray, to_row: np.ndarray, colour_model: dict[str, Any],
    depth_max_m: float = 1.6,
) -> dict[str, Any]:  # fmt: skip
    """Replace each fruit's map radius by its keyframe-depth radius (module doc) where the rays support
    one; record the evidence per fruit (``depth_fit``) and for the run (the two sides' radii of the same
    fruit against each other, the run's own measure of how well a radius is known)."""
    foliage = (np.asarray(colour_model["foliage_lab_mean"]), np.asarray(colour_model["foliage_lab_cov"]))
    models = [(np.asarray(f.colour_lab, float), f.lab_cov) for f in fruits]
    views = gather_views(fruits, keyframes, K, to_row, models, foliage, depth_max_m)
    neighbours = _neighbours(fruits)
    refitted, side_diffs, depth_r, outlines = 0, [], [], []
    for f, vs, others in zip(fruits, views, neighbours, strict=True):
        fit = fit_rays(vs, f.centre, f.radius_m, PASS_SIGMA_M, group=view_groups(vs)) if vs else None
        centre = f.centre if fit is None else fit.centre
        outlines.append(outline_radius(keyframes, K, to_row, centre, f.radius_m, others, depth_max_m,
                                       None if fit is None else _pass_shift(vs, fit)))  # fmt: skip
        depth_r.append(None if fit is None else fit.radius_m)
        if fit is None:
            if outlines[-1] is None:
                f.trustworthy = False
                f.reasons.append("no keyframe saw it whole: radius from the fused map")
            continue
        _adopt(f, fit)
        refitted += 1
        diff = _side_difference(vs, f)
        if diff is not None:
            side_diffs.append(diff)
    evidence = combine(fruits, depth_r, outlines, side_diffs)
    return {"fruit_refitted": refitted, "fruit": len(fruits), **evidence}


def _pass_shift(views: list[View], fit: RayFit):
    """keyframe index -> the fit's offset of the pass of the depth view nearest it in the sequence."""
    kf = np.array([v.keyframe for v in views])
    group = view_groups(views)

    def shift(k: int) -> np.ndarray:
        g = group[int(np.argmin(np.abs(kf - k)))]
        return fit.offsets_m[g] if g < len(fit.offsets_m) else np.zeros(3)

    return shift


def _neighbours(fruits: list) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per fruit, the centres and radii of the others within reach of touching it (truss neighbours)."""
    from scipy.spatial import cKDTree

    if not fruits:
        return []
    centres = np.array([f.centre for f in fruits])
    radii = np.array([f.radius_m for f in fruits])
    close = cKDTree(centres).query_ball_point(centres, 2 * RADIUS_BOUNDS_M[1] + 0.01)
    return [
        (centres[[j for j in c if j != i]], radii[[j for j in c if j != i]])
        for i, c in enumerate(sorted(c) for c in close)
    ]


def _adopt(f, fit: RayFit) -> None:
    """The fruit takes the depth fit's radius; its verdict is the depth fit's (reasons about the map's
    radius give way, those about its support stay)."""
    f.tsdf_radius_m, f.radius_m = f.radius_m, fit.radius_m
    f.depth_fit = fit.record()
    f.reasons = [r for r in f.reasons if not r.startswith("radius held at")]
    weak = []
    if min(abs(fit.radius_m - b) for b in RADIUS_BOUNDS_M) < 2e-4:
        weak.append(f"keyframe-depth radius held at the {1000 * fit.radius_m:.0f} mm bound")
    if fit.views < MIN_VIEWS or fit.points < MIN_POINTS:
        weak.append(f"keyframe-depth radius from {fit.views} views, {fit.points} rays")
    if fit.coverage < MIN_COVERAGE:
        weak.append(f"keyframe depth covers only {fit.coverage:.2f} of the sphere")
    f.reasons += weak
    f.trustworthy = not f.reasons


def _side_difference(vs: list[View], f) -> float | None:
    """Radius from the views of one side of the row minus that from the other (None: seen from one)."""
    side = np.array([side_of(v) for v in vs])
    if side.all() or not side.any():
        return None
    wide = (0.015, 0.040)  # not held to the fruit bounds: the spread itself is the figure
    fits = [fit_rays([v for v, s in zip(vs, side, strict=True) if s == k], f.centre, f.radius_m, None,
                     bounds=wide) for k in (False, True)]  # fmt: skip
    if any(x is None or x.points < MIN_POINTS for x in fits):
        return None
    return fits[0].radius_m - fits[1].radius_m
