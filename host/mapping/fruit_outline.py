"""Fruit radius from its outline in the colour keyframes: a second measurement beside the depth's.

A sphere's silhouette seen from any camera is a circle of angular radius asin(r / |c|) about the
direction to its centre c. The colour image resolves that edge far better than a D435i's depth resolves
the surface at 0.5 m (the depth's error grows with z^2 and mixes at the silhouette; the colour edge is a
step between two surfaces). Per keyframe that sees the fruit whole: radial profiles from the projected
centre of the fruit-vs-background colour score (Fisher direction between the fruit's own CIELAB chroma
and the foliage's, learnt on the map, no constant), each profile's edge where the score crosses halfway
between its inside and outside levels (sub-pixel, bilinear), kept only where the arc is unoccluded: the
inside is the fruit's colour, the outside is another colour, nothing nearer than the fruit lies just
outside it (depth) and no truss neighbour's disc is there. The kept edge points, on the plane normal to
the centre direction, are fitted by a circle (centre free; views whose arcs cover less than half of it
are left out) -> angular radius alpha; the distance D to the centre comes from the same view's depth on
the inner disc (a sphere of angular radius alpha: range = D (cos t - sqrt(sin^2 alpha - sin^2 t)) at angle
t from the centre), so the radius D sin(alpha) needs no pose at all. The views' radii give the fruit's
radius (median) and its own spread (robust SD across views / sqrt(views)).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

N_DIRECTIONS = 48
MIN_CONTRAST = 3.0  # score units (SDs of the fruit's own chroma along the Fisher direction)
MIN_ARC_FRACTION = 0.25  # of the directions, per view
MIN_VIEWS = 3
MIN_SPAN = 0.35  # 1 - |mean of the edge points' unit directions|: 0.36 for a half circle, 1 all round


def _bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.remap(img.astype(np.float32), u.astype(np.float32), v.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)  # fmt: skip


def chromaticity(rgb: np.ndarray) -> np.ndarray:
    """(r, g) chromaticity of linear RGB (sRGB decoded): independent of the shading's brightness, which
    falls towards a fruit's rim and would pull a lightness-bearing edge inwards."""
    lin = (rgb.astype(np.float32) / 255.0) ** 2.2 + 1e-4
    return lin[..., :2] / lin.sum(axis=-1, keepdims=True)


def view_score(chroma: np.ndarray, u0: float, v0: float, rpx: float) -> np.ndarray | None:
    """Score image (fruit high, unit SD on the fruit's pixels): the Fisher direction between this view's
    own inner disc (< 0.45 r) and its ring outside (1.5-1.85 r), learnt from the view, no constant."""
    h, w = chroma.shape[:2]
    vv, uu = np.mgrid[0:h, 0:w]
    d = np.hypot(uu - u0, vv - v0) / rpx
    inner, ring = chroma[d < 0.45], chroma[(d > 1.5) & (d < 1.85)]
    if len(inner) < 8 or len(ring) < 8:
        return None
    ci, co = np.cov(inner.T) + np.eye(2) * 1e-6, np.cov(ring.T) + np.eye(2) * 1e-6
    wv = np.linalg.solve(ci + co, inner.mean(0) - ring.mean(0))
    sd = math.sqrt(max(float(wv @ ci @ wv), 1e-18))
    return (chroma @ (wv / sd)).astype(np.float32)


def _edges_in_view(kf, K, c_cam, radius, others_cam) -> np.ndarray | None:
    """Edge points (pixel u, v) of the fruit's unoccluded arcs in one keyframe, or None."""
    h, wid = kf.depth_mm.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    z = c_cam[2]
    u0, v0, rpx = fx * c_cam[0] / z + cx, fy * c_cam[1] / z + cy, fx * radius / z
    reach = 1.9 * rpx + 2
    if rpx < 4 or not (reach <= u0 < wid - reach and reach <= v0 < h - reach):
        return None
    x0, y0 = int(u0 - reach), int(v0 - reach)
    x1, y1 = int(u0 + reach) + 2, int(v0 + reach) + 2
    score = view_score(chromaticity(kf.color[y0:y1, x0:x1]), u0 - x0, v0 - y0, rpx)
    if score is None:
        return None
    u0, v0 = u0 - x0, v0 - y0  # window coordinates from here on
    depth_win = kf.depth_mm[y0:y1, x0:x1]
    h, wid = depth_win.shape
    ang = np.linspace(0, 2 * np.pi, N_DIRECTIONS, endpoint=False)
    steps = np.arange(0.2, 1.86, 0.05)  # in units of the expected radius (the centre may be off)
    uu = u0 + np.outer(np.cos(ang), steps) * rpx
    vv = v0 + np.outer(np.sin(ang), steps) * rpx
    prof = _bilinear(score, uu, vv)
    depth = depth_win.astype(np.float32) / 1000.0
    out_d = depth[
        np.clip(np.rint(vv[:, -8:]), 0, h - 1).astype(int),
        np.clip(np.rint(uu[:, -8:]), 0, wid - 1).astype(int),
    ]
    pts = []
    for k in range(N_DIRECTIONS):
        inside = float(np.median(prof[k, (steps > 0.25) & (steps < 0.55)]))
        outside = float(np.median(prof[k, steps > 1.6]))
        if inside - outside < MIN_CONTRAST:
            continue  # no edge of this fruit's colour against another here (a neighbour, or hidden)
        d = out_d[k][out_d[k] > 0]
        if len(d) and np.median(d) < z - 0.5 * radius:
            continue  # something nearer than the fruit just outside: the edge is the occluder's
        if _neighbour_in_direction(ang[k], u0 + x0, v0 + y0, rpx, others_cam, K):
            continue
        half = 0.5 * (inside + outside)
        below = np.flatnonzero((prof[k, :-1] >= half) & (prof[k, 1:] < half))
        below = below[(steps[below] > 0.45) & (steps[below] < 1.6)]
        if len(below) != 1:
            continue  # no single crossing: texture, or two surfaces
        i = below[0]
        frac = (prof[k, i] - half) / max(prof[k, i] - prof[k, i + 1], 1e-6)
        s = steps[i] + frac * (steps[i + 1] - steps[i])
        pts.append((x0 + u0 + math.cos(ang[k]) * s * rpx, y0 + v0 + math.sin(ang[k]) * s * rpx))
    if len(pts) < MIN_ARC_FRACTION * N_DIRECTIONS:
        return None
    return np.asarray(pts)


def _neighbour_in_direction(a, u0, v0, rpx, others_cam, K) -> bool:
    """Does a truss neighbour's projected disc come within 1.6 radii of the fruit's centre along ``a``?"""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    d = np.array([math.cos(a), math.sin(a)])
    for oc, orad in others_cam:
        if oc[2] <= 0.05:
            continue
        du = np.array([fx * oc[0] / oc[2] + cx - u0, fy * oc[1] / oc[2] + cy - v0])
        along = float(du @ d)
        across = abs(float(du[0] * d[1] - du[1] * d[0]))
        if along > 0 and across < fx * orad / oc[2] + 0.3 * rpx and along - fx * orad / oc[2] < 1.6 * rpx:
            return True
    return False


def _angular_radius(pts_px: np.ndarray, K: np.ndarray, c_cam: np.ndarray) -> float | None:
    """Circle fit of the edge points on the plane normal to the centre direction: tan(angular radius)."""
    rays = np.column_stack([(pts_px[:, 0] - K[0, 2]) / K[0, 0], (pts_px[:, 1] - K[1, 2]) / K[1, 1],
                            np.ones(len(pts_px))])  # fmt: skip
    axis = c_cam / np.linalg.norm(c_cam)
    e1 = np.cross(axis, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    t = rays / (rays @ axis)[:, None]  # on the plane at unit distance along the axis
    xy = np.column_stack([t @ e1, t @ e2])
    ang = np.arctan2(xy[:, 1], xy[:, 0])
    if 1.0 - abs(np.mean(np.exp(1j * ang))) < MIN_SPAN:
        return None  # a short arc does not fix the centre, and a radius about a guessed one is biased
    a = np.column_stack([2 * xy, np.ones(len(xy))])
    sol, *_ = np.linalg.lstsq(a, np.sum(xy * xy, axis=1), rcond=None)
    r2 = sol[2] + sol[:2] @ sol[:2]
    return math.sqrt(r2) if r2 > 0 else None


def centre_distance(kf, K: np.ndarray, c_cam: np.ndarray, alpha: float, min_pixels: int = 10) -> float | None:
    """Distance to the fruit's centre from this view's own depth: a ray at angle t from the centre
    direction meets a sphere of angular radius ``alpha`` at range D (cos t - sqrt(sin^2 alpha - sin^2 t));
    D is the median over the depth pixels of the inner disc (t < 0.6 alpha). The map's centre is not used
    for it: the map's passes disagree by ~1 cm, which would be 2 % of radius at 0.5 m."""
    h, w = kf.depth_mm.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    axis = c_cam / np.linalg.norm(c_cam)
    u0, v0, rpx = fx * axis[0] / axis[2] + cx, fy * axis[1] / axis[2] + cy, fx * math.tan(alpha) / axis[2]
    reach = int(0.6 * rpx) + 1
    vv, uu = np.mgrid[int(v0) - reach : int(v0) + reach + 2, int(u0) - reach : int(u0) + reach + 2]
    ok = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    uu, vv = uu[ok], vv[ok]
    z = kf.depth_mm[vv, uu].astype(float) / 1000.0
    rays = np.column_stack([(uu - cx) / fx, (vv - cy) / fy, np.ones(len(uu))])
    norm = np.linalg.norm(rays, axis=1)
    cos_t = (rays @ axis) / norm
    sin2 = 1.0 - cos_t**2
    inner = (z > 0) & (sin2 < (0.6 * math.sin(alpha)) ** 2)
    if inner.sum() < min_pixels:
        return None
    ranges = z[inner] * norm[inner]
    d = ranges / (cos_t[inner] - np.sqrt(math.sin(alpha) ** 2 - sin2[inner]))
    near = np.abs(d - np.linalg.norm(c_cam)) < 0.05  # not a leaf in front, not the background
    return float(np.median(d[near])) if near.sum() >= min_pixels else None


def _recentre(pts_px: np.ndarray, K: np.ndarray, c_cam: np.ndarray) -> np.ndarray | None:
    """The centre moved (same distance) onto the circle fitted to the edge points when they cover half
    of it or more and it moved by more than 0.3 px; None otherwise."""
    u0, v0 = K[0, 0] * c_cam[0] / c_cam[2] + K[0, 2], K[1, 1] * c_cam[1] / c_cam[2] + K[1, 2]
    ang = np.arctan2(pts_px[:, 1] - v0, pts_px[:, 0] - u0)
    if 1.0 - abs(np.mean(np.exp(1j * ang))) < MIN_SPAN:
        return None
    a = np.column_stack([2 * pts_px, np.ones(len(pts_px))])
    sol, *_ = np.linalg.lstsq(a, np.sum(pts_px * pts_px, axis=1), rcond=None)
    if math.hypot(sol[0] - u0, sol[1] - v0) < 0.3:
        return None
    ray = np.array([(sol[0] - K[0, 2]) / K[0, 0], (sol[1] - K[1, 2]) / K[1, 1], 1.0])
    return float(np.linalg.norm(c_cam)) * ray / np.linalg.norm(ray)


def outline_radius(
    keyframes: list, K: np.ndarray, to_row: np.ndarray, centre: np.ndarray, radius: float,
    others: tuple[np.ndarray, np.ndarray] | None = None, depth_max_m: float = 1.6,
    view_shift: Any = None,
) -> dict[str, Any] | None:  # fmt: skip
    """The fruit's radius from its outlines (module doc); ``view_shift(k)``: where keyframe k sees the
    centre moved (the depth fit's offset of its pass). {radius_m, sd_m, view_sd_m, views, side_m (the
    median radius of the views from each aisle, row-frame y < 0 then > 0; None where too few)} or None."""
    radii, sides = [], []
    for k, kf in enumerate(keyframes):
        cam_to_row = to_row @ kf.pose
        row_to_cam = np.linalg.inv(cam_to_row)
        shift = np.zeros(3) if view_shift is None else view_shift(k)  # the depth fit's pass offset
        c_cam = row_to_cam[:3, :3] @ (centre + shift) + row_to_cam[:3, 3]
        if not 0.15 < c_cam[2] < depth_max_m:
            continue
        others_cam = [(row_to_cam[:3, :3] @ oc + row_to_cam[:3, 3], orad) for oc, orad in zip(*(others or ((), ())), strict=True)]  # fmt: skip
        pts = None
        for _ in range(3):  # re-centred on the outline found: the map's centre may be off by mm
            pts = _edges_in_view(kf, K, c_cam, radius, others_cam)
            moved = None if pts is None else _recentre(pts, K, c_cam)
            if moved is None:
                break
            c_cam = moved
        tan_a = None if pts is None else _angular_radius(pts, K, c_cam)
        dist = None if tan_a is None else centre_distance(kf, K, c_cam, math.atan(tan_a))
        if dist is not None:
            radii.append(dist * math.sin(math.atan(tan_a)))
            sides.append(bool(cam_to_row[1, 3] > 0))
    if len(radii) < MIN_VIEWS:
        return None
    r, side = np.asarray(radii), np.asarray(sides)
    med = float(np.median(r))
    sd = 1.4826 * float(np.median(np.abs(r - med)))
    per_side = [
        float(np.median(r[side == k])) if (side == k).sum() >= MIN_VIEWS else None for k in (False, True)
    ]
    return {"radius_m": med, "sd_m": max(sd, 1e-4) * 1.25 / math.sqrt(len(r)), "view_sd_m": sd,
            "views": len(r), "side_m": per_side}  # fmt: skip
