"""The turntable's table top and the camera rig, fitted together to the table's outline.

A pose-less run's rig (host.scale: the camera relative to the table axis, up to scale) comes from a
few hundred matches and the outlines of what turns; on a weakly textured plant it stays degrees off,
and a table found on such a rig is off too. The table top itself is the best target there is: a disc
centred on the axis, the same in every view (it turns into itself), whose outline in the image is an
ellipse that fixes the rig's three angles and the disc's height and radius (five numbers, as many as an
ellipse has). The scene mask's static part (in the mask of nearly every view: table, pot, anything
round on the axis) has the top's far half and the side's near lower edge on its outline; both circles
are fitted to that outline together with the rig (a truncated cost: where the pot hides the far edge
the points say nothing).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import structlog

from host.scale import TurntableRig, rig_from_params, rig_params

__all__ = ["TableFit", "fit_table_with_rig", "static_region"]

log = structlog.get_logger()

_RING = np.linspace(0.0, 2 * np.pi, 180, endpoint=False)
# a table fit is no table when its circle shrank below this share of the radius it started from, or
# it turned the rig's axis further than this (fits that held: 0.25-4 deg; seed 3014's point: 65 deg)
MIN_TABLE_RADIUS_SHARE = 0.5
MAX_TABLE_AXIS_CHANGE_DEG = 10.0


@dataclass(frozen=True)
class TableFit:
    """The table top (height ``z`` below the cameras, ``radius``; model units), the side's
    ``thickness``, the rig they were fitted with, and how well the outline fits (rms px over the
    circle points that found the outline, and the share that did)."""

    rig: TurntableRig
    z: float
    radius: float
    thickness: float
    rms_px: float
    support: float
    axis_change_deg: float
    start_radius: float = math.nan  # the radius the fit started from
    cost: float = math.nan  # the fit's own objective: mean squared capped distance (px^2)

    @property
    def degenerate(self) -> str | None:
        """Why this fit is no table (None when it may be one): a circle shrunk to a point follows
        any outline (seed 3014: radius 0, "support" 100 %, the axis turned 65 deg), and a rig
        turned by more than a few degrees is no refinement of the one the matches gave."""
        if not self.radius >= MIN_TABLE_RADIUS_SHARE * self.start_radius:
            return (
                f"its radius shrank to {self.radius / self.start_radius:.0%} of the start's "
                f"(< {MIN_TABLE_RADIUS_SHARE:.0%})"
            )
        if self.axis_change_deg > MAX_TABLE_AXIS_CHANGE_DEG:
            return f"it turned the axis by {self.axis_change_deg:.1f} deg (> {MAX_TABLE_AXIS_CHANGE_DEG:.0f} deg)"
        return None

    def summary(self) -> dict:
        return {
            "rms_px": round(self.rms_px, 3),
            "support": round(self.support, 3),
            "axis_change_deg": round(self.axis_change_deg, 3),
            "radius_over_distance": round(self.radius / self.rig.distance, 4),
            "height_over_distance": round(-self.z / self.rig.distance, 4),
            "cost_px2": round(self.cost, 3),
        }


def static_region(scene_masks: dict[str, np.ndarray], share: float = 0.9) -> np.ndarray:
    """Pixels in the scene mask of at least ``share`` of the views: what does not change as the table
    turns (the table, a round pot, the light box's fixed parts)."""
    return np.mean([np.asarray(m, bool) for m in scene_masks.values()], axis=0) >= share


def _outline_distance(region: np.ndarray) -> np.ndarray:
    """Distance (px) of every pixel to the region's outline (between its last pixel inside and its
    first outside: the mean of the distances to both; the frame's border is no outline)."""
    region = region.astype(np.uint8)
    kernel = np.ones((3, 3), np.uint8)
    inner = region - cv2.erode(region, kernel, borderType=cv2.BORDER_REPLICATE)
    outer = cv2.dilate(region, kernel, borderType=cv2.BORDER_REPLICATE) - region
    to_inner = cv2.distanceTransform((1 - inner).astype(np.uint8), cv2.DIST_L2, 5)
    to_outer = cv2.distanceTransform((1 - outer).astype(np.uint8), cv2.DIST_L2, 5)
    return 0.5 * (to_inner + to_outer)


def _circle_halves(pose: np.ndarray, matrix: np.ndarray, z: float, radius: float, far: bool):
    """Pixels of the half of the circle (radius, height z on the axis) farther from (or nearer to)
    the camera than its centre."""
    points = np.column_stack([radius * np.cos(_RING), radius * np.sin(_RING), np.full_like(_RING, z)])
    cam = points @ pose[:3, :3].T + pose[:3, 3]
    centre = pose[:3, :3] @ [0.0, 0.0, z] + pose[:3, 3]
    keep = (cam[:, 2] > centre[2]) if far else (cam[:, 2] < centre[2])
    keep &= cam[:, 2] > 1e-6
    cam = cam[keep]
    uv = cam[:, :2] / cam[:, 2:3] * [matrix[0, 0], matrix[1, 1]] + [matrix[0, 2], matrix[1, 2]]
    return uv


def _sample(distance: np.ndarray, uv: np.ndarray, cap: float) -> tuple[np.ndarray, np.ndarray]:
    """(distance to the outline at each point, bilinear; whether the point is in the frame, at
    least ``cap`` px from its border: an outline cut by the frame is no outline there)."""
    h, w = distance.shape
    inside = (uv[:, 0] >= cap) & (uv[:, 1] >= cap) & (uv[:, 0] <= w - 1 - cap) & (uv[:, 1] <= h - 1 - cap)
    values = np.full(len(uv), cap, np.float64)
    if inside.any():
        from scipy.ndimage import map_coordinates

        values[inside] = map_coordinates(distance, uv[inside][:, ::-1].T, order=1, mode="nearest")
    return np.minimum(values, cap), inside


def _cost_terms(params, distance, rig_distance, matrix, cap, edge_distance=None):
    """Distances (capped) of the top's far half and the bottom's near half to the outline, and of
    the top's near half (the edge between the lit top and its side) to the image's edges."""
    pose = rig_from_params(params[:3], rig_distance)
    z, radius, thickness = params[3], abs(params[4]), abs(params[5])
    far, far_in = _sample(distance, _circle_halves(pose, matrix, z, radius, True), cap)
    near, near_in = _sample(distance, _circle_halves(pose, matrix, z - thickness, radius, False), cap)
    parts, total = [far[far_in], near[near_in]], len(far_in) + len(near_in)
    if edge_distance is not None:
        top, top_in = _sample(edge_distance, _circle_halves(pose, matrix, z, radius, False), cap)
        parts.append(top[top_in])
        total += len(top_in)
    return np.concatenate(parts), total


def _fit_cost(start, distance, edge_distance, rig_distance, matrix, cap):
    """Mean squared capped distance of the circles' points to the outline and edges; the fit may not
    push the circles out of the frame to escape them (fewer points seen than 60 % of the start's)."""
    seen_at_start = len(_cost_terms(start, distance, rig_distance, matrix, cap, edge_distance)[0])

    def cost(params) -> float:
        values, _ = _cost_terms(params, distance, rig_distance, matrix, cap, edge_distance)
        if len(values) < max(20, 0.6 * seen_at_start):
            return cap**2
        return float(np.mean(values**2))

    return cost


def _nelder_mead(cost, origin: np.ndarray, steps: np.ndarray):
    from scipy.optimize import minimize

    simplex = np.vstack([origin, origin + np.diag(steps)])
    return minimize(
        cost,
        origin,
        method="Nelder-Mead",
        options={"initial_simplex": simplex, "xatol": 1e-6, "fatol": 1e-5, "maxfev": 600},
    )


def fit_table_with_rig(
    static: np.ndarray,
    rig: TurntableRig,
    matrix: np.ndarray,
    z: float,
    radius: float,
    thickness: float | None = None,
    cap_px: float = 3.0,
    edges: np.ndarray | None = None,
    hold_rig: bool = False,
) -> TableFit:
    """Rig angles, table height, radius and side thickness that put the top's far half and the
    side's near lower edge on the static region's outline, and the top's near half on ``edges``
    (Nelder-Mead from the given rig and table; distances capped: hidden or absent parts of the
    outline do not pull). ``hold_rig``: the rig's angles stay, the table's three figures move."""
    distance = _outline_distance(static)
    edge_distance = None
    if edges is not None:
        edge_distance = cv2.distanceTransform((~edges).astype(np.uint8), cv2.DIST_L2, 5)
    thickness = 0.13 * radius if thickness is None else thickness
    start = np.concatenate([rig_params(rig.cam_from_table_at_zero), [z, radius, thickness]])
    steps = np.array([math.radians(1.0)] * 3 + [0.02 * abs(z), 0.02 * radius, 0.3 * thickness])
    best = start
    # coarse to fine: a wide cap first (the outline pulls from afar), the given one last; the tilt
    # towards the camera is the weakest direction, so the coarse pass also starts tilted both ways
    for cap, tilts in ((3 * cap_px, (0.0,) if hold_rig else (0.0, -1.5, 1.5)), (cap_px, (0.0,))):
        cost = _fit_cost(start, distance, edge_distance, rig.distance, matrix, cap)
        if hold_rig:
            held = start[:3]
            fit = _nelder_mead(
                lambda table, c=cost, h=held: c(np.concatenate([h, table])), best[3:], steps[3:]
            )
            best = np.concatenate([held, fit.x])
        else:
            fits = [_nelder_mead(cost, best + [math.radians(t), 0, 0, 0, 0, 0], steps) for t in tilts]
            best = min(fits, key=lambda f: f.fun).x
        steps = steps * 0.3
    values, total = _cost_terms(best, distance, rig.distance, matrix, cap_px, edge_distance)
    found = values[values < 0.75 * cap_px]
    pose = rig_from_params(best[:3], rig.distance)
    change = math.degrees(math.acos(np.clip(pose[:3, 2] @ rig.axis_in_camera, -1.0, 1.0)))
    fitted = TurntableRig(
        pose, pose[:3, 2].copy(), rig.distance, rig.rms_sampson_px, rig.matches, rig.pairs, "table"
    )
    result = TableFit(
        fitted,
        float(best[3]),
        float(abs(best[4])),
        float(abs(best[5])),
        float(np.sqrt(np.mean(found**2))) if len(found) else float("inf"),
        len(found) / max(total, 1),
        change,
        float(radius),
        float(np.mean(values**2)) if len(values) else cap_px**2,
    )
    log.info("table and rig fitted to the table's outline", degenerate=result.degenerate, **result.summary())
    return result


@dataclass(frozen=True)
class RimFit:
    """The pot's rim: a circle on the axis (height ``z``, ``radius``; model units) whose far half runs
    along the static region's outline, above the table and inside it."""

    z: float
    radius: float
    support: float
    rms_px: float

    def summary(self) -> dict:
        return {
            "z": self.z,
            "radius": self.radius,
            "support": round(self.support, 3),
            "rms_px": round(self.rms_px, 3),
        }


def fit_rim(
    static: np.ndarray,
    rig: TurntableRig,
    matrix: np.ndarray,
    table_z: float,
    table_radius: float,
    cap_px: float = 3.0,
) -> RimFit | None:
    """The pot's rim on a rig and table already fitted: the circle on the axis, between 5 % of the
    table's radius above the table and the cameras' height, narrower than 85 % of the table, whose
    far half best follows the static outline (a round pot turns into itself like the table; the
    leaves move and are not in the static region), then refined. None when no circle follows it
    over half of its far half."""
    from scipy.optimize import minimize

    distance = _outline_distance(static)
    pose = rig.cam_from_table_at_zero
    heights = table_z + table_radius * np.linspace(0.05, 3.0, 120)
    heights = heights[heights < -0.02 * rig.distance]
    radii = table_radius * np.linspace(0.1, 0.85, 76)

    # the table's own far edge is on the outline too, and circles above it can run along it: points
    # there say nothing about a rim
    table_edge = np.zeros(static.shape, np.uint8)
    for u, v in np.round(_circle_halves(pose, matrix, table_z, table_radius, True)).astype(int):
        cv2.circle(table_edge, (int(u), int(v)), 3, 1, -1)
    low_z, high_z = heights[0], heights[-1] if len(heights) else table_z

    def share(z: float, r: float) -> tuple[float, float]:
        if not (radii[0] <= r <= radii[-1] and low_z <= z <= high_z):
            return 0.0, float("inf")
        uv = _circle_halves(pose, matrix, z, r, True)
        values, inside = _sample(distance, uv, cap_px)
        u, v = np.round(uv[inside]).astype(int).T if inside.any() else (np.zeros(0, int),) * 2
        on_table = table_edge[v, u] > 0 if inside.any() else np.zeros(0, bool)
        if inside.sum() < 20 or on_table.mean() > 0.3:
            return 0.0, float("inf")
        near = values[inside] < 1.0
        return float(near.mean()), float(np.mean(values[inside] ** 2))

    scores = np.array([[share(z, r)[0] for r in radii] for z in heights])
    if scores.size == 0 or scores.max() < 0.5:
        return None
    k, j = np.unravel_index(int(np.argmax(scores)), scores.shape)

    def cost(params) -> float:
        return share(params[0], abs(params[1]))[1]

    step = (heights[1] - heights[0], radii[1] - radii[0]) if len(heights) > 1 else (0.01, 0.01)
    origin = np.array([heights[k], radii[j]])
    fit = minimize(
        cost,
        origin,
        method="Nelder-Mead",
        options={
            "initial_simplex": np.vstack([origin, origin + np.diag(step)]),
            "xatol": 1e-7,
            "fatol": 1e-6,
        },
    )
    z, r = float(fit.x[0]), float(abs(fit.x[1]))
    support, mean_sq = share(z, r)
    result = RimFit(z, r, support, math.sqrt(mean_sq))
    log.info("pot rim fitted to the static outline", **result.summary())
    return result
