"""The underside no camera sees: closing a visual hull's bottom by the surface around it.

Turntable cameras look down on the object. A bottom point whose outward normal is within the
cameras' elevation of straight down faces away from every view, so no silhouette carves under it:
the hull there is a shallow cone of tangent planes (each view's lowest silhouette ray swept round)
that reaches below the object's true bottom by ``R (1 / cos(elevation) - 1)`` for a round bottom
of radius ``R``: 0.9 mm at 15 deg, 7.6 mm at 40 deg on a 25 mm half-thickness. A tuber resting on
the table is cut off by the table top; one held on a pin above it keeps the whole cone, and its
thickness (and every axis tilted towards the vertical) is over-estimated.

No view, sparse point or photo-consistency can see the cap, and carving with the table or the pin
does not help either (every point of the cone projects inside the object's silhouette in every view:
the table behind it is never seen). The cap is closed by the object's own shape instead:

1. the hull's bottom as a height field (lowest zero crossing per grid column), lightly smoothed, and
   its outward normals; per column, how squarely the best view sees it: the cone's patches are
   tangent to the view that made them and face away from all others (``n . (c - p) <= 0``), so
   ``unseen`` is where no view sees the bottom by more than ``margin_deg``;
2. an ellipsoid fitted (algebraic least squares, refitted without the points 2.5 rms off it) to the
   hull's vertices that some view does see (by their mesh normals, and never over the lower half of
   an unseen column or one next to them: a ragged cone's normals point anywhere), below their median
   height: the seen lower half, whose
   sides the silhouettes pin down to a fraction of a millimetre. A tuber is an ellipsoid with bumps:
   its underside continues the seen lower half's curvature under the cap, where a local fit of the
   band round the cap (tried first: a quadratic height field through its heights and slopes) curved
   too fast and left two thirds of the cone;
3. the unseen columns are carved up to that ellipsoid's lower surface, never above the middle of a
   column and never below the hull (the closure only removes what no view supports); the mesh is
   re-extracted.

A resting object is left alone unless ``close_resting``: the table top already clips the cone, but
leaves the lip round the contact (+2 mm of thickness on seeds 3006, 3017); closed, the ellipsoid is
lowered to touch the table when the fit floats above it, and the contact itself (at or under the
ellipsoid) is never carved. The fit refuses (the hull stays as it was, the report says why) when too few
seen points are left, the quadric is not an ellipsoid or fits badly. ``doubt_m`` compares the lowest
closed point with those of two other fits, on the seen lower two thirds and on the lower half seen
by more than 25 deg: how much the closed bottom depends on the choice of fit (host.turntable_checks
flags a large one). Held above the table, the lowest silhouettes' tangent planes under the cap weigh
in (host.hull_underside_evidence): a closure that meets them takes their figure as its doubt, one that
crosses them far beyond its scatter is refuted and takes its whole extrapolation below the fitted
points; ``doubt_reason`` says which. A held closure that stops short of every one of those planes is
lowered to meet them (the object touches each), and so are the fits its doubt compares it with. Held,
what hangs under the bottom narrower than a 2 mm ball (the pin's stub, before the fit; the cone's ridges
next to the unseen columns, after the carve) is lifted (host.hull_underside_spikes).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import structlog
from scipy.ndimage import binary_dilation, gaussian_filter

from host.dense import HullGrid, HullMesh
from host.hull_underside_evidence import (
    ERROR_PER_OVERREACH,
    OVERREACH_PER_RMS,
    extrapolation_below_seen,
    overreach_refutes,
    silhouette_overreach,
    touch_silhouettes,
)
from host.hull_underside_spikes import spike_lift
from host.mesh import marching_cubes
from host.sfm import camera_centre

__all__ = ["UndersideClosure", "close_unseen_underside"]

log = structlog.get_logger()

DOUBT_PERCENTILE = 67  # the second fit's share of the seen points (the lowest)
# the fit takes only hull points some view sees by more than this: next to the unseen cap the hull is
# still the cone of one view's tangent planes, which its neighbours 15 deg round see at a few degrees
# (6 deg let them in: held seeds 3007, 3018, 3117 closed 1.7-2.0 mm too deep; 15 deg: 0.1-0.8 mm; an
# exact ellipsoid's silhouettes: 0.1 mm -> 0.2-0.3 mm)
FIT_MARGIN_DEG = 15.0
# the doubt also refits on the hull points seen more squarely than this: a bottom that is no
# ellipsoid's (a bump under the belly) moves with the points the fit takes (held seed 3018: 19.6 ->
# 21.9 mm at 25 deg, the true bottom at 22.8 mm, thickness +3.7 mm; 3007: 16.6 -> 16.0 mm, +1.2 mm)
DOUBT_MARGIN_DEG = 25.0
# the cone's ridges lie next to the unseen columns (host.hull_underside_spikes): a ring this wide
# round them is no seen skin either (held seed 3568: a 1 mm ring left 0 fitted points over 1 mm outside
# the true skin, against 33 with none)
CONE_RING_M = 0.002


@dataclass
class UndersideClosure:
    """What closing the unseen underside did (``closed`` False: the hull is unchanged, ``reason`` why)."""

    closed: bool
    reason: str = ""
    unseen_columns: int = 0
    band_columns: int = 0
    depth_m: float = 0.0  # largest lift of the bottom (cone tip to closure)
    extrapolation_m: float = 0.0  # largest distance from an unseen column to the band
    fit_rms_m: float = 0.0
    doubt_m: float = 0.0  # the closed bottom's lowest point: lower-half fit against lower-two-thirds fit
    volume_removed_m3: float = 0.0
    resting: bool = False  # the hull stands on the table: left as it is
    overreach_m: float = 0.0  # held: how far the ellipsoid crosses the silhouettes under the cap (p95)
    fits_doubt_m: float = 0.0  # held: the fits' disagreement alone (doubt_m also weighs the silhouettes)
    below_fit_m: float = 0.0  # held: the closed bottom below the lowest point the ellipsoid was fitted to
    doubt_reason: str = ""  # what the doubt stands for when it is not the fits' disagreement
    touch_shift_m: float = 0.0  # held: how far the closure was lowered to touch the silhouettes' planes
    short_fits_doubt_m: float = 0.0  # held, lowered: the fits' disagreement before lowering
    spike_lift_m: float = 0.0  # held: the deepest stub or ridge lifted under the closed bottom
    spike_columns: int = 0

    def summary(self) -> dict:
        out = {
            "closed": self.closed,
            "resting": self.resting,
            "unseen_columns": self.unseen_columns,
            "band_columns": self.band_columns,
            "depth_m": round(self.depth_m, 6),
            "extrapolation_m": round(self.extrapolation_m, 6),
            "fit_rms_m": round(self.fit_rms_m, 6),
            "doubt_m": round(self.doubt_m, 6) if math.isfinite(self.doubt_m) else None,
            "volume_removed_m3": float(f"{self.volume_removed_m3:.4g}"),
        }
        if not self.resting and self.closed:
            fits = round(self.fits_doubt_m, 6) if math.isfinite(self.fits_doubt_m) else None
            out.update(
                overreach_m=round(self.overreach_m, 6),
                below_fit_m=round(self.below_fit_m, 6),
                fits_doubt_m=fits,
                touch_shift_m=round(self.touch_shift_m, 6),
                short_fits_doubt_m=round(self.short_fits_doubt_m, 6)
                if math.isfinite(self.short_fits_doubt_m)
                else None,
                spike_lift_m=round(self.spike_lift_m, 6),
                spike_columns=self.spike_columns,
            )
        if self.doubt_reason:
            out["doubt_reason"] = self.doubt_reason
        return {**out, "reason": self.reason} if self.reason else out


def bottom_surface(field: np.ndarray, origin: np.ndarray, spacing: float) -> np.ndarray:
    """Height of the lowest zero crossing of each (x, y) column of the field (NaN: empty column)."""
    inside = field > 0
    has = inside.any(axis=2)
    low = np.maximum(np.argmax(inside, axis=2), 1)  # lowest inside node per column
    rows, cols = np.indices(low.shape)
    here, below = field[rows, cols, low], field[rows, cols, low - 1]
    fraction = np.where(here - below > 0, here / np.maximum(here - below, 1e-12), 0.0)
    height = origin[2] + spacing * (low - np.clip(fraction, 0.0, 1.0))
    return np.where(has, height, np.nan)


def _smoothed(height: np.ndarray, valid: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing of a height field with holes (normalised by the weights)."""
    filled = np.where(valid, height, 0.0)
    weight = gaussian_filter(valid.astype(np.float64), sigma)
    return np.where(valid, gaussian_filter(filled, sigma) / np.maximum(weight, 1e-9), np.nan)


def _best_view_cosine(xyz: np.ndarray, normals: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Per surface point, the largest cosine between its outward normal and the ray to a camera."""
    best = np.full(len(xyz), -1.0)
    for centre in centres:
        ray = centre - xyz
        ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-12)
        np.maximum(best, np.einsum("ij,ij->i", ray, normals), out=best)
    return best


@dataclass(frozen=True)
class Ellipsoid:
    """``(p - centre)^T shape (p - centre) = 1``."""

    centre: np.ndarray
    shape: np.ndarray  # symmetric positive definite (1 / metres^2)

    def lowest_z(self) -> float:
        """Height of its lowest point (the support function downwards)."""
        return float(self.centre[2] - math.sqrt(np.linalg.inv(self.shape)[2, 2]))

    def lower_z(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Lowest z where the vertical line through (x, y) meets it (NaN where it misses)."""
        a = self.shape
        dx, dy = x - self.centre[0], y - self.centre[1]
        half_lin = a[0, 2] * dx + a[1, 2] * dy
        const = a[0, 0] * dx * dx + 2 * a[0, 1] * dx * dy + a[1, 1] * dy * dy - 1.0
        disc = half_lin * half_lin - a[2, 2] * const
        root = (-half_lin - np.sqrt(np.maximum(disc, 0.0))) / a[2, 2]
        return np.where(disc >= 0, self.centre[2] + root, np.nan)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """First-order geometric distance of points to its surface (value over gradient)."""
        offset = points - self.centre
        value = np.einsum("ij,jk,ik->i", offset, self.shape, offset) - 1.0
        gradient = 2 * offset @ self.shape
        return value / np.maximum(np.linalg.norm(gradient, axis=1), 1e-12)


def fit_ellipsoid(points: np.ndarray) -> Ellipsoid | None:
    """Algebraic least-squares quadric through ``points`` (on centred, scaled coordinates, for
    conditioning); None when it is not an ellipsoid."""
    mean = points.mean(axis=0)
    scale = float(np.abs(points - mean).max()) or 1.0
    x, y, z = ((points - mean) / scale).T
    design = np.column_stack(
        [x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z, 2 * x, 2 * y, 2 * z, np.ones_like(x)]
    )
    q = np.linalg.svd(design, full_matrices=False)[2][-1]
    a = np.array([[q[0], q[3], q[4]], [q[3], q[1], q[5]], [q[4], q[5], q[2]]])
    g, c = q[6:9], q[9]
    values = np.linalg.eigvalsh(a)
    if values.max() < 0:
        a, g, c = -a, -g, -c
        values = -values[::-1]
    if values.min() <= 0:
        return None
    # q^T a q + 2 g . q + c = 0  ->  (q - m)^T a (q - m) = m^T a m - c, with m = -a^-1 g
    centre = -np.linalg.solve(a, g)
    level = float(centre @ a @ centre - c)
    if level <= 0:
        return None
    return Ellipsoid(mean + scale * centre, a / (level * scale**2))


def close_unseen_underside(
    hull: HullMesh,
    cam_from_world: Mapping[str, np.ndarray],
    *,
    margin_deg: float = 6.0,
    smooth_voxels: float = 1.5,
    min_fit_points: int = 200,
    max_fit_rms_m: float = 0.0012,
    floor_z: float | None = None,
    close_resting: bool = False,
) -> tuple[HullMesh, UndersideClosure]:
    """The hull with its unseen underside closed by the ellipsoid of its seen lower half (module doc)."""
    grid = hull.grid
    centres = np.array([camera_centre(pose) for pose in cam_from_world.values()])
    unseen, bottom, gx, gy = _unseen_bottom(grid, centres, margin_deg, smooth_voxels)
    report = UndersideClosure(False, unseen_columns=int(unseen.sum()))
    if floor_z is not None and np.nanmin(bottom) < floor_z + 1.5 * grid.spacing:
        # resting: the table top clipped the cone; what is left is the lip round the contact
        report.resting = True
        if not close_resting:
            report.reason = "the object rests on the table, whose top closes its bottom"
            return hull, report
    if not report.resting and _lift_spikes(
        field := hull.grid.field.copy(), grid.origin, grid.spacing, report
    ):
        # held: the pin's stub off the bottom before anything is fitted to it or judged by it
        hull = HullMesh(
            *marching_cubes(field, grid.origin, grid.spacing),
            None,
            HullGrid(grid.origin, grid.spacing, field),
        )
        grid = hull.grid
        unseen, bottom, gx, gy = _unseen_bottom(grid, centres, margin_deg, smooth_voxels)
        report.unseen_columns = int(unseen.sum())
    if not unseen.any():
        report.reason = "every part of the bottom is seen"
        return hull, report
    from host.dense import vertex_normals

    normals = vertex_normals(hull.vertices, hull.faces)
    best = _best_view_cosine(hull.vertices, normals, centres)
    # the cone's facets are unseen by their columns' heights, whatever the mesh's normals say there
    seen = (best > math.sin(math.radians(margin_deg))) & ~_over_unseen(hull.vertices, grid, unseen, bottom)
    lower = seen & (hull.vertices[:, 2] < np.median(hull.vertices[seen, 2])) if seen.any() else seen
    lower &= best > math.sin(math.radians(FIT_MARGIN_DEG))
    report.band_columns = int(lower.sum())
    if lower.sum() < min_fit_points:
        report.reason = f"only {int(lower.sum())} seen hull points below the middle (< {min_fit_points})"
        return hull, report
    fit = _robust_ellipsoid(hull.vertices[lower])
    if fit is None:
        report.reason = "the seen lower half is not ellipsoid-like (the fitted quadric is not closed)"
        return hull, report
    ellipsoid, report.fit_rms_m = fit
    if report.fit_rms_m > max_fit_rms_m:
        report.reason = f"the seen lower half fits an ellipsoid to {report.fit_rms_m * 1e3:.2f} mm rms only"
        return hull, report
    if report.resting and ellipsoid.lowest_z() > floor_z:
        # it stands on the table: its bottom touches the table top, however the fit floats
        ellipsoid = Ellipsoid(ellipsoid.centre - [0.0, 0.0, ellipsoid.lowest_z() - floor_z], ellipsoid.shape)
    closure = np.full(bottom.shape, np.nan)
    closure[unseen] = ellipsoid.lower_z(gx[unseen], gy[unseen])
    held = not report.resting
    if held:  # the object touches every lowest silhouette's tangent plane (host.hull_underside_evidence)
        fitted_closure = closure
        closure, report.touch_shift_m = touch_silhouettes(closure, bottom, unseen)
        if report.touch_shift_m:  # short of the planes: the fits as fitted still say how far off it was
            report.short_fits_doubt_m = _fits_doubt(
                hull.vertices, seen, best, bottom, fitted_closure, unseen, gx, gy, False
            )
    report.doubt_m = _fits_doubt(hull.vertices, seen, best, bottom, closure, unseen, gx, gy, held)
    if not report.resting:  # a resting object's lowest point is the table's
        _silhouette_doubt(report, hull.vertices[lower], bottom, closure, unseen)
    return _carve(hull, bottom, closure, unseen, report)


def _fits_doubt(vertices, seen, best, bottom, closure, unseen, gx, gy, touch: bool) -> float:
    """The closure's lowest point against those of the two other fits (module doc); ``touch``: each
    moved down to the silhouettes' planes first, as the closure was."""
    fitted = vertices[seen & (best > math.sin(math.radians(FIT_MARGIN_DEG)))]
    doubt = _closure_doubt(fitted, bottom, closure, unseen, gx, gy, touch)
    squarely = seen & (best > math.sin(math.radians(DOUBT_MARGIN_DEG)))
    squarely &= vertices[:, 2] < np.median(vertices[seen, 2])
    return max(doubt, _refit_doubt(vertices[squarely], bottom, closure, unseen, gx, gy, touch))


def _silhouette_doubt(report: UndersideClosure, fitted: np.ndarray, bottom, closure, unseen) -> None:
    """Held above the table, the doubt by the lowest silhouettes' tangent planes under the cap
    (host.hull_underside_evidence): a closing ellipsoid that crosses them by far more than its scatter
    on the seen skin is refuted, and the bottom may lie anywhere between the ellipsoid's and the lowest
    fitted point; otherwise the largest of the planes' figure, the fits' disagreement, each fit
    lowered to the planes as the closure was (before, fits that stopped short of them disagreed by
    their shortfall: held tuning seeds 3402 / 3436, 1.30 / 1.79 mm untouched, 0.63 / 0.64 touched),
    and, for a closure that was lowered, how far and the fits' disagreement as fitted (module doc of
    host.hull_underside_evidence: lowered, the bottom stayed 1-2.5 mm high)."""
    report.fits_doubt_m = report.doubt_m
    report.overreach_m = silhouette_overreach(closure, bottom, unseen)
    lifted = np.where(np.isfinite(closure), np.maximum(closure, bottom), bottom)
    report.below_fit_m = extrapolation_below_seen(float(np.nanmin(lifted[unseen])), fitted[:, 2])
    crossing, by_planes = f"{report.overreach_m * 1e3:+.2f} mm", ERROR_PER_OVERREACH * abs(report.overreach_m)
    lowered = f", lowered {report.touch_shift_m * 1e3:.2f} mm to meet them" if report.touch_shift_m else ""
    if overreach_refutes(report.overreach_m, report.fit_rms_m):
        report.doubt_m = max(report.doubt_m, report.below_fit_m)
        report.doubt_reason = (
            f"the ellipsoid of the seen lower half crosses the silhouettes under the unseen bottom by "
            f"{crossing} (> {OVERREACH_PER_RMS:g} x its {report.fit_rms_m * 1e3:.2f} mm rms on the seen "
            f"skin): the bottom is no ellipsoid's, it may lie anywhere up to {report.below_fit_m * 1e3:.1f} "
            f"mm above the closure"
        )
    elif by_planes >= report.doubt_m:
        report.doubt_m = by_planes
        report.doubt_reason = (
            f"the closed bottom meets the silhouettes' tangent planes under the unseen bottom {crossing} off"
            f"{lowered} (crossing them: too deep; short of them: too shallow), about {by_planes * 1e3:.1f} mm of "
            f"bottom"
        )
    elif max(report.touch_shift_m, report.short_fits_doubt_m) > report.doubt_m:
        # a closure short of the planes keeps the doubt of its fits as fitted: lowered to the planes it was
        # still 1-2.5 mm above the true bottom on held seeds 3402 / 3436 / 3271 and fresh 3509 (seen: the
        # lowered fits agreed to 0.56 mm there, -3.06 % unflagged; as fitted 1.26 mm), and the lowering
        # itself is a doubt (planes that a grown lower outline put too low drag the closure down)
        report.doubt_m = max(report.touch_shift_m, report.short_fits_doubt_m)
        report.doubt_reason = (
            f"the closed bottom stopped short of the silhouettes' tangent planes under the unseen bottom"
            f"{lowered}; the fits of the seen skin as fitted put its lowest point {report.short_fits_doubt_m * 1e3:.1f}"
            f" mm apart: a bottom bulkier than the seen lower half's ellipsoid, or lower outlines cut"
        )
    elif lowered:
        report.doubt_reason = (
            f"the closed bottom meets the silhouettes' tangent planes under the unseen bottom{lowered}; fits "
            f"of the seen skin lowered to them put its lowest point {report.doubt_m * 1e3:.1f} mm apart"
        )


def _closure_doubt(seen_vertices, bottom, closure, unseen, gx, gy, touch: bool = False) -> float:
    """How much the closed bottom depends on the fit: the lowest point of the closure from the seen
    lower half against that from the seen lower two thirds (a lower third alone is ill-conditioned:
    0.9 mm apart on an exact ellipsoid); inf when the
    second fit fails."""
    part = seen_vertices[seen_vertices[:, 2] < np.percentile(seen_vertices[:, 2], DOUBT_PERCENTILE)]
    return _refit_doubt(part, bottom, closure, unseen, gx, gy, touch)


def _refit_doubt(part, bottom, closure, unseen, gx, gy, touch: bool = False) -> float:
    """The lowest point of the closure against that of an ellipsoid fitted to ``part`` (inf when that
    fit fails)."""
    fit = _robust_ellipsoid(part) if len(part) >= 100 else None
    if fit is None:
        return math.inf
    other = np.full(bottom.shape, np.nan)
    other[unseen] = fit[0].lower_z(gx[unseen], gy[unseen])
    if touch:
        other = touch_silhouettes(other, bottom, unseen)[0]

    def lowest(heights):
        lifted = np.where(np.isfinite(heights), np.maximum(heights, bottom), bottom)
        return float(np.nanmin(lifted[unseen]))

    return abs(lowest(closure) - lowest(other))


def _unseen_bottom(grid: HullGrid, centres: np.ndarray, margin_deg: float, smooth_voxels: float):
    """(columns whose bottom no view sees by more than ``margin_deg``, the bottom heights, column x, y)."""
    spacing = grid.spacing
    bottom = bottom_surface(grid.field, grid.origin, spacing)
    valid = np.isfinite(bottom)
    smooth = _smoothed(bottom, valid, smooth_voxels)
    slope_x, slope_y = np.gradient(smooth, spacing)
    xs = grid.origin[0] + spacing * np.arange(bottom.shape[0])
    ys = grid.origin[1] + spacing * np.arange(bottom.shape[1])
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    usable = valid & np.isfinite(slope_x) & np.isfinite(slope_y)
    normals = np.stack([slope_x, slope_y, -np.ones_like(slope_x)], axis=-1)
    normals /= np.linalg.norm(np.nan_to_num(normals), axis=-1, keepdims=True).clip(1e-12)
    seen = np.full(bottom.shape, -1.0)
    xyz = np.stack([gx, gy, smooth], axis=-1)
    seen[usable] = _best_view_cosine(xyz[usable], normals[usable], centres)
    # the bottom proper: surfaces steeper than 70 deg are the sides, which the silhouettes carve
    floorish = usable & (np.hypot(slope_x, slope_y) < math.tan(math.radians(70.0)))
    return floorish & (seen < math.sin(math.radians(margin_deg))), bottom, gx, gy


def _over_unseen(vertices: np.ndarray, grid: HullGrid, unseen: np.ndarray, bottom: np.ndarray) -> np.ndarray:
    """Per vertex, whether it lies in the lower half of an unseen column or of one within
    ``CONE_RING_M`` of them: the uncarved cone and its ridges. A ragged cone (every view's tangent
    plane cut by its neighbours' into ridges and slivers) has mesh normals pointing anywhere, and
    those looked squarely seen: held seed 3568 (cameras at 30-34 deg, a 9 mm keel under a 34 mm lift)
    fitted 261 cone points 2-7 mm below the true bottom into the seen lower half, 1.56 mm rms,
    refused; without them 0.7-0.8 mm."""
    if not unseen.any():
        return np.zeros(len(vertices), bool)
    ring = max(1, int(round(CONE_RING_M / grid.spacing)))
    zone = binary_dilation(unseen, iterations=ring) & np.isfinite(bottom)
    cols = np.round((vertices[:, :2] - grid.origin[:2]) / grid.spacing).astype(int)
    cols = np.clip(cols, 0, np.array(unseen.shape) - 1)
    column_height = (grid.field > 0).sum(axis=2) * grid.spacing
    middle = np.where(zone, bottom + 0.5 * column_height, -np.inf)
    return vertices[:, 2] < middle[cols[:, 0], cols[:, 1]]


def _robust_ellipsoid(points: np.ndarray):
    """((A, (b, c)), rms distance) of an ellipsoid fitted twice, the second time without the points
    farther than 2.5 rms from the first (bumps, the pin's stub); None when it is no ellipsoid."""
    fit = fit_ellipsoid(points)
    if fit is None:
        return None
    distance = np.abs(fit.distance(points))
    rms = float(np.sqrt(np.mean(distance**2)))
    kept = points[distance <= 2.5 * rms]
    if len(kept) >= 0.5 * len(points):
        refit = fit_ellipsoid(kept)
        if refit is not None:
            fit = refit
            rms = float(np.sqrt(np.mean(fit.distance(kept) ** 2)))
    return fit, rms


def _lift_spikes(field: np.ndarray, origin: np.ndarray, spacing: float, report: UndersideClosure) -> bool:
    """Carve (in place) what hangs under the bottom narrower than a ball (host.hull_underside_spikes),
    never above the middle of a column; whether anything was."""
    bottom = bottom_surface(field, origin, spacing)
    lift = spike_lift(bottom, spacing)
    lift = np.minimum(lift, 0.5 * (field > 0).sum(axis=2) * spacing)
    lifted = lift > 0
    if not lifted.any():
        return False
    report.spike_lift_m = max(report.spike_lift_m, float(lift.max()))
    report.spike_columns += int(lifted.sum())
    z_nodes = origin[2] + spacing * np.arange(field.shape[2])
    floor_cap = np.where(lifted, bottom + lift, -np.inf)[:, :, None]
    np.minimum(field, (z_nodes[None, None, :] - floor_cap).astype(np.float32), out=field)
    return True


def _carve(hull: HullMesh, bottom, closure, unseen, report: UndersideClosure):
    """Carve the unseen columns up to the closure (never above the middle of a column) and re-mesh."""
    from scipy.ndimage import distance_transform_edt

    grid = hull.grid
    spacing = grid.spacing
    # never above the middle of the column: the closure is the bottom, not a cut through the object
    height = (grid.field > 0).sum(axis=2) * spacing
    closure = np.minimum(closure, bottom + 0.5 * height)
    lift = np.where(unseen & np.isfinite(closure), closure - bottom, 0.0)
    carve = lift > 0
    if not carve.any():
        report.reason = "the fitted bottom lies below the hull's"
        return hull, report
    field = grid.field.copy()
    z_nodes = grid.origin[2] + spacing * np.arange(field.shape[2])
    floor_cap = np.where(carve, closure, -np.inf)[:, :, None]
    np.minimum(field, (z_nodes[None, None, :] - floor_cap).astype(np.float32), out=field)
    if not report.resting:  # held: the cone's ridges left outside the unseen columns
        _lift_spikes(field, grid.origin, spacing, report)
    vertices, faces = marching_cubes(field, grid.origin, spacing)
    closed = HullMesh(vertices, faces, None, HullGrid(grid.origin, spacing, field))
    report.closed = True
    report.depth_m = float(lift[carve].max())
    seen_bottom = np.isfinite(bottom) & ~unseen
    report.extrapolation_m = float(distance_transform_edt(~seen_bottom)[carve].max() * spacing)
    report.volume_removed_m3 = hull.volume - closed.volume
    log.info("underside closed", **report.summary())
    return closed, report
