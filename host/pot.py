"""The pot under a plant, found by its shape whatever its colour.

A pot is a surface of revolution standing on the table: in the visual hull of everything on the table
(pot, soil, plant), its horizontal slices from the foot upwards are filled discs whose radius grows
linearly (a cone frustum, or stays put: a cylinder) up to the rim. Above the rim the hull closes into
the cone over the opening that no camera can carve, so the radius falls; leaves come higher up and
are neither discs nor on the line.

Each slice is measured as a circle by its wall, not by its area: the hull's field is followed out from
the slice's centre along ``ANGLE_BINS`` directions to its first zero crossing (sub-voxel), and a circle
is fitted to the crossings that agree with it. A leaf hanging over the side, or a wedge the masks
failed to carve, takes a few directions and leaves the circle alone (an area or farthest-node measure
was pulled by both: the rim was lost on a quarter of the varied scenes). ``support`` is the share of
directions on the circle.

``find_pot`` walks the slices up from the table, keeping those on one frustum line (a few unsupported
slices may interrupt the wall), and puts the rim where the radius leaves the line; the rim height is
refined to where the wall's line meets the falling cone above it. Its figures go into the result:
``confidence`` is the share of the wall between the foot and the rim (directions x slices) that lies on
the fitted frustum; ``line_rms_rel`` how straight the wall is; ``rim_narrowing`` how fast the hull
narrows above the rim (a rim hidden under leaves does not). A bottom that is no pot is refused; a pot
whose figures fall short of the bounds is returned with its ``problems`` (never trusted).

Works in any unit (pose-less models are scaled by the pot itself).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.errors import ReconstructionError
from host.dense import HullMesh

__all__ = ["PotFit", "SliceCircle", "find_pot", "pot_surface", "slice_circles"]

ANGLE_BINS = 90
MIN_SLICE_SUPPORT = 0.5  # share of a slice's directions on its circle for it to count as pot wall
MAX_WALL_GAP = 3  # unsupported slices tolerated inside the wall (a leaf over the side)
MIN_SLICES = 6
MIN_CONFIDENCE = 0.6  # share of the wall on the frustum: below it the pot is not trusted
MAX_LINE_RMS = 0.015  # radius rms off the frustum line, relative to the rim radius (walls: 0.3-0.4 %)
MIN_RIM_NARROWING = 0.5  # radius lost per height above a clear rim (cameras up to ~60 deg above it)
MAX_FOOT_GAP_SLICES = 3  # the wall starts this many slices above the lowest one at most
# a rim's lip: the hull may widen off the wall's line this many slices above it before the cone over
# the opening, by this share of the wall's radius at most (wider: a leaf lying on the rim)
LIP_SLICES = 3
MAX_LIP_WIDENING = 0.1
START_CANDIDATES = 8  # the wall is walked from each of the lowest round slices
# the cone over the opening is read on its straight part, not on the two slices just above the wall:
# near the rim every view bounds it almost alike and the hull is the least of their pixel-quantised
# outlines, inside the true cone (the simulator's true masks and poses, seed 3172, 0.67 mm pixels:
# 0.46 mm inside at the rim, 0.29 at 2 mm above it, 0.17 at 4, 0.01 at 6; half that at twice the
# resolution). Read just above the wall the rim came 0.21 mm low there (3209: 0.17; posed plants'
# height above the rim leant +0.2 to +0.5 mm on 15/15 fresh seeds); on the straight part -0.03 and
# -0.06 mm. Higher up the cone bends with the views' polygon (its slope 2.14 -> 2.26 per mm on 3172)
CONE_SLICES = 5  # slices above the wall the cone may be read on
CONE_START = 2  # the top ones of them start its line ...
CONE_TOLERANCE = 0.05  # ... and each lower slice within this share of the spacing of it extends it


@dataclass(frozen=True)
class SliceCircle:
    """One horizontal slice of the hull measured as a circle by its wall."""

    z: float
    radius: float
    centre: tuple[float, float]
    support: float  # share of the directions whose wall lies on the circle


@dataclass(frozen=True)
class PotFit:
    rim_z: float
    foot_z: float
    top_diameter: float
    centre_xy: tuple[float, float]
    roundness: float  # mean share of each wall slice's directions on its circle
    line_rms_rel: float
    slices: int
    problems: tuple[str, ...]
    confidence: float = 1.0  # share of the wall (directions x slices, foot to rim) on the frustum
    rim_narrowing: float = 0.0  # radius the hull loses per unit of height above the rim

    @property
    def confident(self) -> bool:
        return not self.problems

    def summary(self) -> dict:
        return {
            "rim_z": self.rim_z,
            "foot_z": self.foot_z,
            "top_diameter": self.top_diameter,
            "centre_xy": list(self.centre_xy),
            "roundness": round(self.roundness, 4),
            "line_rms_rel": round(self.line_rms_rel, 4),
            "slices": self.slices,
            "confidence": round(self.confidence, 4),
            "rim_narrowing": round(self.rim_narrowing, 3),
            "confident": self.confident,
            "problems": list(self.problems),
        }


# ---------------------------------------------------------------------------------------- slices

_DIRECTIONS = np.linspace(-np.pi, np.pi, ANGLE_BINS, endpoint=False) + np.pi / ANGLE_BINS
_UNIT = np.column_stack([np.cos(_DIRECTIONS), np.sin(_DIRECTIONS)])


def _wall_crossings(layer: np.ndarray, centre_ij: np.ndarray, step: float = 0.25) -> np.ndarray:
    """Distance (in nodes) from ``centre_ij`` to the first zero crossing of ``layer`` along every
    direction (linear between samples); nan where the ray leaves the grid without one."""
    from scipy.ndimage import map_coordinates

    reach = float(np.hypot(*layer.shape))
    radii = np.arange(0.0, reach, step)
    coords = centre_ij[:, None, None] + _UNIT.T[:, :, None] * radii[None, None, :]  # (2, bins, samples)
    values = map_coordinates(layer, coords.reshape(2, -1), order=1, mode="constant", cval=-1.0)
    values = values.reshape(ANGLE_BINS, len(radii))
    outside = values <= 0
    first = np.where(outside.any(axis=1), outside.argmax(axis=1), -1)
    out = np.full(ANGLE_BINS, np.nan)
    ok = first > 0
    rows = np.nonzero(ok)[0]
    before, after = values[rows, first[ok] - 1], values[rows, first[ok]]
    fraction = before / np.maximum(before - after, 1e-12)
    out[ok] = radii[first[ok] - 1] + fraction * step
    return out


def _circle_through(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares (algebraic) circle through 2-D points: centre and radius."""
    design = np.column_stack([2 * points, np.ones(len(points))])
    target = (points**2).sum(axis=1)
    (cx, cy, c), *_ = np.linalg.lstsq(design, target, rcond=None)
    return np.array([cx, cy]), float(np.sqrt(max(c + cx * cx + cy * cy, 0.0)))


def _slice_circle(layer: np.ndarray, spacing: float) -> tuple[np.ndarray, float, float] | None:
    """(centre in nodes, radius in nodes, support) of one slice's field, or None when it holds too
    little to be a wall. Three rounds: crossings from the centre, circle through those that agree
    with their median, the centre moved to it."""
    inside = layer > 0
    if inside.sum() < 12:
        return None
    centre = np.argwhere(inside).mean(axis=0)
    radius, support = 0.0, 0.0
    for _ in range(3):
        if layer[tuple(np.round(centre).astype(int))] <= 0:
            return None  # the centre is outside: a ring or a crescent, not a disc
        crossings = _wall_crossings(layer, centre)
        valid = np.isfinite(crossings)
        if valid.sum() < ANGLE_BINS // 3:
            return None
        median = float(np.median(crossings[valid]))
        tolerance = max(1.5, 0.05 * median)  # in nodes
        agree = valid & (np.abs(crossings - median) <= tolerance)
        if agree.sum() < 8:
            return None
        points = centre + _UNIT[agree] * crossings[agree, None]
        centre, radius = _circle_through(points)
        if not (0 <= centre[0] < layer.shape[0] and 0 <= centre[1] < layer.shape[1]):
            return None
        support = float(agree.mean())
    return centre, radius, support


def slice_circles(hull: HullMesh) -> list[SliceCircle | None]:
    """Every horizontal slice of the hull's field as a circle (None: too little to measure)."""
    grid = hull.grid
    out: list[SliceCircle | None] = []
    for k in range(grid.field.shape[2]):
        fit = _slice_circle(np.asarray(grid.field[:, :, k], np.float64), grid.spacing)
        if fit is None:
            out.append(None)
            continue
        centre, radius, support = fit
        xy = grid.origin[:2] + grid.spacing * centre
        z = float(grid.origin[2] + grid.spacing * k)
        out.append(SliceCircle(z, radius * grid.spacing, (float(xy[0]), float(xy[1])), support))
    return out


# ------------------------------------------------------------------------------------------- wall


def _is_wall(row: SliceCircle | None, spacing: float) -> bool:
    return row is not None and row.support >= MIN_SLICE_SUPPORT and row.radius >= 3 * spacing


def _line(wall: list[SliceCircle]) -> np.ndarray:
    """The frustum's radius against height, the foot slice left out (the floor cuts it)."""
    body = wall[1:] if len(wall) > 3 else wall
    z, r = np.array([w.z for w in body]), np.array([w.radius for w in body])
    return np.polyfit(z, r, 1) if len(body) >= 2 else np.array([0.0, r.mean()])


def _walk_wall(rows: list[SliceCircle | None], start: int, spacing: float) -> tuple[list[int], int]:
    """Indices of the wall's slices from ``start`` up, and the index of the first slice above it
    (where the radius left the frustum line, or the wall stopped being round)."""
    wall, gaps, k = [start], 0, start + 1
    for k in range(start + 1, len(rows)):
        row = rows[k]
        if not _is_wall(row, spacing):
            gaps += 1
            if gaps > MAX_WALL_GAP:
                return wall, wall[-1] + 1
            continue
        members = [rows[i] for i in wall]
        expected = np.polyval(_line(members), row.z) if len(wall) >= 4 else members[-1].radius
        if abs(row.radius - expected) > max(0.75 * spacing, 0.02 * expected):
            return wall, k
        wall.append(k)
        gaps = 0
    return wall, min(k + 1, len(rows))


def _rim_height(rows, wall: list[int], above: int, coeffs: np.ndarray, spacing: float) -> tuple[float, float]:
    """(rim height, narrowing): where the wall's line meets the cone over the opening (its straight
    part, ``_cone_past_rounding``; else the line through the two slices above the wall), within a
    slice of the wall's top; the narrowing, read on those two slices, is how much
    faster that cone loses radius per unit of height than the wall gains it (~1/tan of the camera's
    elevation over the rim; 0 when the slices above do not narrow: leaves on the rim)."""
    top = rows[wall[-1]]
    nxt = rows[above] if above < len(rows) else None
    after = rows[above + 1] if above + 1 < len(rows) else None
    if nxt is None or after is None:
        return top.z + 0.5 * spacing, 0.0
    slope = (after.radius - nxt.radius) / (after.z - nxt.z)
    narrowing = float(coeffs[0] - slope)
    if narrowing <= 0 or nxt.radius >= np.polyval(coeffs, nxt.z):
        return top.z + 0.5 * spacing, max(narrowing, 0.0)
    cone = _cone_past_rounding(rows, above, spacing)
    if cone is not None and coeffs[0] - cone[0] > 0:
        slope, offset = cone
    else:  # the cone: r = nxt.radius + slope (z - nxt.z)
        offset = nxt.radius - slope * nxt.z
    # wall: r = a z + b
    z = (offset - coeffs[1]) / (coeffs[0] - slope)
    return float(np.clip(z, top.z - spacing, nxt.z)), narrowing


def _cone_past_rounding(rows, above: int, spacing: float) -> np.ndarray | None:
    """(slope, offset) of the cone over the opening on its straight part: of the up to ``CONE_SLICES``
    narrowing slices from the first above the wall, the top ``CONE_START`` and, downwards, each next
    one within ``CONE_TOLERANCE`` (of the spacing) of the line through those above it. None when no
    such line is found (too few slices: leaves, the stem)."""
    cone = []
    for k in range(above, min(above + CONE_SLICES, len(rows))):
        row = rows[k]
        if not _is_wall(row, spacing) or (cone and row.radius >= cone[-1].radius):
            break
        cone.append(row)
    if len(cone) < CONE_START:
        return None
    z, r = np.array([row.z for row in cone]), np.array([row.radius for row in cone])
    first = len(cone) - CONE_START
    fit = np.polyfit(z[first:], r[first:], 1)
    if np.max(np.abs(np.polyval(fit, z[first:]) - r[first:])) > CONE_TOLERANCE * spacing:
        return None  # the top slices are no line
    while first > 0 and abs(np.polyval(fit, z[first - 1]) - r[first - 1]) <= CONE_TOLERANCE * spacing:
        first -= 1
        fit = np.polyfit(z[first:], r[first:], 1)
    return fit


def _narrowing_past_lip(rows, above: int, coeffs: np.ndarray) -> float:
    """How much faster than the wall widens the hull narrows past a lip: the widest of the first
    ``LIP_SLICES`` slices above the wall (within ``MAX_LIP_WIDENING`` of its line) and the next two
    measured after it. Posed seed 3094: the two slices above the wall 4 % wider than its line, then falling
    3.5 faster than the wall widens; read from the first slice above the wall, the hull "narrowed
    0.00" and its clear rim was flagged. 0 when nothing narrows there."""
    window = [k for k in range(above, min(above + LIP_SLICES, len(rows))) if rows[k] is not None]
    if not window:
        return 0.0
    peak = max(window, key=lambda k: rows[k].radius)
    if rows[peak].radius > (1 + MAX_LIP_WIDENING) * np.polyval(coeffs, rows[peak].z):
        return 0.0
    beyond = [rows[k] for k in range(peak + 1, min(peak + 1 + LIP_SLICES, len(rows))) if rows[k] is not None]
    if len(beyond) < 2:
        return 0.0
    nxt, after = beyond[:2]
    return max(float(coeffs[0] - (after.radius - nxt.radius) / (after.z - nxt.z)), 0.0)


def find_pot(hull: HullMesh) -> PotFit:
    """The pot at the bottom of ``hull`` (z up, the table below it). Raises ``ReconstructionError``
    when the bottom of the hull is no round, straight-sided wall; a wall whose figures fall short is
    returned with ``problems``."""
    spacing = hull.grid.spacing
    rows = slice_circles(hull)
    lowest = next((k for k, row in enumerate(rows) if row is not None), None)
    starts = [k for k, row in enumerate(rows) if _is_wall(row, spacing)][:START_CANDIDATES]
    if not starts or lowest is None:
        raise ReconstructionError("pot: no round slice at the bottom of the hull (no pot under the plant?)")
    # the longest wall from the lowest round slices: a flange at the foot (a shadow in the masks)
    # is no start
    wall, above = max((_walk_wall(rows, k, spacing) for k in starts), key=lambda found: len(found[0]))
    start = wall[0]
    if len(wall) < MIN_SLICES:
        raise ReconstructionError(
            f"pot: only {len(wall)} round slices on one line at the bottom of the hull "
            f"(need {MIN_SLICES}); no pot?"
        )
    members = [rows[k] for k in wall]
    coeffs = _line(members)
    body = members[1:] if len(members) > 3 else members
    residual = np.array([w.radius - np.polyval(coeffs, w.z) for w in body])
    rim_z, drop = _rim_height(rows, wall, above, coeffs, spacing)
    if drop < MIN_RIM_NARROWING:
        drop = max(drop, _narrowing_past_lip(rows, above, coeffs))
    rim_radius = float(np.polyval(coeffs, rim_z))
    line_rms = float(np.sqrt(np.mean(residual**2))) / rim_radius
    roundness = float(np.mean([w.support for w in members]))
    # the share of the whole wall, foot to rim, seen on the frustum: slices missing count as nothing
    confidence = float(sum(w.support for w in members) / (wall[-1] - lowest + 1))
    problems = _problems(confidence, line_rms, drop, start - lowest)
    return PotFit(
        rim_z=rim_z,
        foot_z=float(members[0].z - 0.5 * spacing),
        top_diameter=2 * rim_radius,
        centre_xy=members[-1].centre,
        roundness=roundness,
        line_rms_rel=line_rms,
        slices=len(wall),
        problems=tuple(problems),
        confidence=confidence,
        rim_narrowing=drop,
    )


def _problems(confidence: float, line_rms: float, narrowing: float, foot_gap: int) -> list[str]:
    checks = (
        (
            confidence < MIN_CONFIDENCE,
            f"pot: only {confidence:.0%} of its wall lies on one frustum (< {MIN_CONFIDENCE:.0%}): not a "
            f"clear pot",
        ),
        (line_rms > MAX_LINE_RMS, f"pot: sides not straight (radius rms {line_rms:.1%} of the rim radius)"),
        (
            narrowing < MIN_RIM_NARROWING,
            f"pot: no clear rim (the hull narrows by {narrowing:.2f} of its height above it, want >= "
            f"{MIN_RIM_NARROWING}; leaves on the rim?)",
        ),
        (
            foot_gap > MAX_FOOT_GAP_SLICES,
            f"pot: its round wall starts {foot_gap} slices above the hull's foot",
        ),
    )
    return [message for failed, message in checks if failed]


def pot_surface(hull: HullMesh, pot: PotFit) -> np.ndarray:
    """Hull vertices of the pot alone (at or below its rim, within its radius)."""
    v = hull.vertices
    within = np.linalg.norm(v[:, :2] - np.asarray(pot.centre_xy), axis=1) <= 0.5 * pot.top_diameter * 1.05
    return v[(v[:, 2] <= pot.rim_z) & within]
