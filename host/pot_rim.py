"""The pot's rim circle fitted in the model's table frame wherever the pot stands.

A pose-less run whose hull shows no pot takes the rim from the static outline (host.turntable_table
``fit_rim``): pixels in the scene mask of nearly every view. That holds a pot on the axis, which turns
into itself. A pot standing a distance ``d`` off the axis sweeps round it as the table turns; what
every view covers at the rim's height is the disc of radius ``r - d`` on the axis, so that circle is too
small by ``d`` and the scale from the rim's diameter too large by ``r / (r - d)`` (fresh seeds 3028,
3032, 3039: pots 22-25 mm off the axis, scales +52 to +58 %), while its height above the table still
agrees with the prior's height (hence the large spread between the two).

Here the rim is the circle that is fixed in the table frame (centre ``(cx, cy)``, height ``z``, radius
``r``) and, carried round by each view's pose, puts its far half on that view's own outline or image
edges in every view: the static fit gives its height and ``r - d``, a grid over the offset ``d`` and its
direction finds the centre, then all four are refined (Nelder-Mead on capped pixel distances). Its
figures say how well the views support it: ``support`` is the mean share of the far half within a
pixel of an outline or edge, ``views_supported`` the share of views where most of it is.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np
import structlog

from host.turntable_masks import project

__all__ = ["AnywhereRim", "fit_rim_anywhere", "rim_targets"]

log = structlog.get_logger()

_T = np.linspace(0.0, 2 * np.pi, 120, endpoint=False)
CAP_PX = 3.0  # pixel distances beyond this say only "not here" (a leaf or the soil hides the rim)
ON_EDGE_PX = 1.0
MIN_VIEW_SHARE = 0.5  # a view supports the rim when this share of its far half is on an edge
OFFSET_STEPS = 25  # grid over the centre's offset from the axis, 0 to 1.2 x the static radius
DIRECTION_STEPS = 36


@dataclass(frozen=True)
class AnywhereRim:
    """The rim in the table frame (model units): centre, height, radius and its support."""

    centre_xy: tuple[float, float]
    z: float
    radius: float
    support: float  # mean share of the far half within ON_EDGE_PX of an outline or an edge
    views_supported: float  # share of views with MIN_VIEW_SHARE of their far half on one
    rms_px: float  # of the capped distances

    @property
    def offset(self) -> float:
        return math.hypot(*self.centre_xy)

    def summary(self) -> dict:
        return {
            "centre_xy": [float(c) for c in self.centre_xy],
            "offset": self.offset,
            "z": self.z,
            "radius": self.radius,
            "support": round(self.support, 3),
            "views_supported": round(self.views_supported, 3),
            "rms_px": round(self.rms_px, 3),
        }


def rim_targets(images: Mapping[str, np.ndarray], scene_masks: Mapping[str, np.ndarray]) -> dict:
    """Per view, the pixel distance to the nearest outline of its scene mask or edge of its image
    (the rim's far half lies on the outline where the light box is behind it, on an edge where the
    table is)."""
    targets = {}
    for name, image in images.items():
        if name not in scene_masks:
            continue
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        edges = cv2.Canny(cv2.GaussianBlur(grey, (0, 0), 1.0), 10, 30) > 0
        mask = np.asarray(scene_masks[name]).astype(np.uint8)
        outline = (mask ^ cv2.erode(mask, np.ones((3, 3), np.uint8))) > 0
        targets[name] = cv2.distanceTransform((~(edges | outline)).astype(np.uint8), cv2.DIST_L2, 5)
    return targets


def _far_half_distances(params, poses, matrix, targets, table_edge) -> list[np.ndarray]:
    """Per view, the distances (px) of the circle's far half to that view's targets (points off the
    frame or on the table's own far edge left out)."""
    cx, cy, z, r = params
    circle = np.column_stack([cx + r * np.cos(_T), cy + r * np.sin(_T), np.full(len(_T), z)])
    out = []
    for name, pose in poses.items():
        centre = -pose[:3, :3].T @ pose[:3, 3]
        far = (circle[:, :2] - [cx, cy]) @ ([cx, cy] - centre[:2]) > 0
        uv, depth = project(circle[far], pose, matrix)
        u, v = np.round(uv[depth > 1e-9]).astype(int).T
        target = targets[name]
        inside = (u >= 0) & (v >= 0) & (u < target.shape[1]) & (v < target.shape[0])
        u, v = u[inside], v[inside]
        keep = table_edge[v, u] == 0
        out.append(target[v[keep], u[keep]])
    return out


def _score(distances: list[np.ndarray]) -> tuple[float, float, float]:
    """(mean share on an edge, share of views supporting, mean capped squared distance)."""
    shares = np.array([float(np.mean(d < ON_EDGE_PX)) if len(d) >= 10 else 0.0 for d in distances])
    capped = [np.minimum(d, CAP_PX) ** 2 for d in distances if len(d) >= 10]
    cost = float(np.mean(np.concatenate(capped))) if capped else CAP_PX**2
    return float(shares.mean()), float(np.mean(shares >= MIN_VIEW_SHARE)), cost


def _table_edge_mask(shape, pose, matrix, table_z: float, table_radius: float) -> np.ndarray:
    """Pixels within 3 px of the table top's outline (the same in every view: it turns into itself)."""
    from host.turntable_table import _circle_halves

    mask = np.zeros(shape, np.uint8)
    for far in (True, False):
        for u, v in np.round(_circle_halves(pose, matrix, table_z, table_radius, far)).astype(int):
            cv2.circle(mask, (int(u), int(v)), 3, 1, -1)
    return mask


def fit_rim_anywhere(
    targets: Mapping[str, np.ndarray],
    poses: Mapping[str, np.ndarray],
    matrix: np.ndarray,
    start_z: float,
    start_radius: float,
    table_z: float,
    table_radius: float,
) -> AnywhereRim | None:
    """The rim of the module doc from the static fit's height ``start_z`` and radius ``start_radius``
    (``r - d``); None when no circle is supported by half of its far half on average."""
    from scipy.optimize import minimize

    poses = {n: np.asarray(p, np.float64) for n, p in poses.items() if n in targets}
    if len(poses) < 3:
        return None
    shape = next(iter(targets.values())).shape
    table_edge = _table_edge_mask(shape, next(iter(poses.values())), matrix, table_z, table_radius)

    def figures(params):
        return _score(_far_half_distances(params, poses, matrix, targets, table_edge))

    best, best_share = None, -1.0
    for d in np.linspace(0.0, 1.2 * start_radius, OFFSET_STEPS):
        for phi in np.linspace(0.0, 2 * np.pi, DIRECTION_STEPS if d > 0 else 1, endpoint=False):
            params = (d * math.cos(phi), d * math.sin(phi), start_z, start_radius + d)
            share = figures(params)[0]
            if share > best_share:
                best, best_share = params, share
    if best is None or best_share < MIN_VIEW_SHARE:
        log.info("pot rim anywhere: no circle on the views' edges", best_share=round(best_share, 3))
        return None
    step = 0.05 * best[3]
    origin = np.array(best)
    fit = minimize(
        lambda p: figures(p)[2] if p[3] > 0 else CAP_PX**2,
        origin,
        method="Nelder-Mead",
        options={
            "initial_simplex": np.vstack([origin, origin + np.diag([step] * 4)]),
            "xatol": 1e-6,
            "fatol": 1e-5,
        },
    )
    params = fit.x if fit.fun <= figures(origin)[2] else origin
    share, views, cost = figures(params)
    rim = AnywhereRim(
        (float(params[0]), float(params[1])),
        float(params[2]),
        float(params[3]),
        share,
        views,
        math.sqrt(cost),
    )
    log.info("pot rim fitted in the table frame", grid_share=round(best_share, 3), **rim.summary())
    return rim
