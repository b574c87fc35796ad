"""A potted plant's hull against its own sparse points (``sparse_outside_hull`` in the summary).

The visual hull contains the object, so every sparse point of the plant lies inside it (or on it). A
point the light box does not refute (``host.turntable_masks.refuted_points``: a wrong match floating
beside the plant is seen against the empty box in most views) that lies well outside the hull is a
part of the plant the masks left out: on seed 3026 the learnt masks kept the pot and the lowest leaf
only, the hull's top stood 138 mm low, and 27 of the plant's sparse points stood above it. The pot
holds most of the sparse points (2,700 of 2,850 there), so the masks' share of points outside, which
counts them all together, did not see it: this check counts the points themselves.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import map_coordinates

__all__ = [
    "check_sparse_outside_hull",
    "check_table_in_hull",
    "check_top_in_masks",
    "check_wall_above_rim",
    "top_rises",
]

# outside the hull's (inflated) surface by more than this: the 3 mm goal of the plant's traits
OUTSIDE_M = 0.003
# this many such points are a missed part; fewer may be stray matches on the table's edge
MIN_POINTS = 5
# points lower than this are the table's: its texture's matches stand a little off it, outside the
# hull (the default plant: 6 points at 11-13 mm flagged a good hull at 1 cm)
ABOVE_TABLE_M = 0.02


def check_sparse_outside_hull(
    hull, points: np.ndarray, refuted: np.ndarray | None, quality: list[str]
) -> dict:
    """How many unrefuted sparse points above the table lie more than ``OUTSIDE_M`` outside the hull
    (its field, metres, > 0 inside); flagged from ``MIN_POINTS`` on, with how far and how high."""
    points = np.asarray(points, dtype=np.float64)
    keep = points[:, 2] > ABOVE_TABLE_M
    if refuted is not None and len(refuted) == len(points):
        keep &= ~np.asarray(refuted, bool)
    candidates = points[keep]
    grid = hull.grid
    coords = ((candidates - grid.origin) / grid.spacing).T
    field = map_coordinates(grid.field, coords, order=1, mode="constant", cval=-1.0)
    outside = candidates[field < -OUTSIDE_M]
    summary = {"points": int(len(candidates)), "outside": int(len(outside))}
    if len(outside):
        summary["highest_above_hull_top_mm"] = round(
            float(outside[:, 2].max() - hull.vertices[:, 2].max()) * 1e3, 1
        )
    if len(outside) >= MIN_POINTS:
        quality.append(
            f"hull: {len(outside)} of the plant's {len(candidates)} sparse points lie more than "
            f"{OUTSIDE_M * 1e3:.0f} mm outside its hull (the highest "
            f"{summary['highest_above_hull_top_mm']:+.0f} mm from the hull's top): the masks left out a "
            f"part of the plant"
        )
    return summary


# the masks holding the table top: the hull's footprint at the table against the table and against
# what stands on it. A pot is a wall: its cross-section widens (or stays) upward, and its foot covers a
# small part of the table (the tuning seeds: 11-13 % of the top, ratio 0.88-0.95 to the section 20 mm up,
# never the table's edge). Masks that hold the table carve a flat cone from the table's disc: on seed
# 3032 (grey pot on a grey table) the footprint covered 88 % of the top, 57 % of its edge, and shrank to
# 0.79 of it 20 mm higher
FOOT_Z_M = 0.004  # the section "at the table": above the floor clip, below any pot's first wall step
ABOVE_Z_M = 0.020  # the section of what stands on the table
MAX_TOP_SHARE = 0.5  # of the table top's area under the footprint
MAX_EDGE_SHARE = 0.25  # of the table's edge (a ring 4-10 mm inside it) under the footprint
MAX_SPREAD = 1.3  # footprint area over the section 20 mm higher


def _section(grid, z: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(inside, x, y, z used) of the hull's horizontal section nearest height ``z``."""
    nx, ny, nz = grid.field.shape
    k = int(np.clip(np.rint((z - grid.origin[2]) / grid.spacing), 0, nz - 1))
    x = grid.origin[0] + grid.spacing * np.arange(nx)
    y = grid.origin[1] + grid.spacing * np.arange(ny)
    xx, yy = np.meshgrid(x, y, indexing="ij")
    return grid.field[:, :, k] > 0, xx, yy, float(grid.origin[2] + grid.spacing * k)


def check_table_in_hull(hull, table_radius: float | None, quality: list[str]) -> dict:
    """Whether the masks hold the table top, from the hull's own footprint: the share of the table's
    top (radius ``table_radius`` on the axis, metres; None when unknown) and of its edge that the
    section at ``FOOT_Z_M`` covers, and that section's area over the section at ``ABOVE_Z_M``; any
    figure over its limit is flagged (heights above the table hold, the rim and the width do not)."""
    grid = hull.grid
    foot, xx, yy, foot_z = _section(grid, FOOT_Z_M)
    above, _, _, above_z = _section(grid, ABOVE_Z_M)
    cell = grid.spacing**2
    foot_area, above_area = float(foot.sum() * cell), float(above.sum() * cell)
    spread = foot_area / max(above_area, cell)
    summary = {
        "foot_z_mm": round(foot_z * 1e3, 1),
        "foot_area_cm2": round(foot_area * 1e4, 1),
        "spread": round(spread, 3),
    }
    problems = []
    if spread > MAX_SPREAD:
        problems.append(
            f"its footprint is {spread:.2f} times its section {above_z * 1e3:.0f} mm higher "
            f"(> {MAX_SPREAD}; a pot's wall does not narrow upward)"
        )
    if table_radius:
        radius = np.hypot(xx, yy)
        top_share = foot_area / (np.pi * table_radius**2)
        ring = (radius > table_radius - 0.010) & (radius < table_radius - 0.004)
        edge_share = float(foot[ring].mean()) if ring.any() else 0.0
        summary |= {"table_radius_mm": round(table_radius * 1e3, 1), "top_share": round(top_share, 3)}
        summary["edge_share"] = round(edge_share, 3)
        if top_share > MAX_TOP_SHARE:
            problems.append(f"its footprint covers {top_share:.0%} of the table top (> {MAX_TOP_SHARE:.0%})")
        if edge_share > MAX_EDGE_SHARE:
            problems.append(
                f"it reaches the table's edge over {edge_share:.0%} of it (> {MAX_EDGE_SHARE:.0%})"
            )
    if problems:
        # the spread alone: a wide foot, or nothing on it (fresh seeds 3055, 3059, 3062, 3063 when the
        # masks lost the pot: 9-141 times the section 20 mm up)
        held = len(problems) > (spread > MAX_SPREAD)
        verdict = "hold the table top" if held else "hold the table top or lost what stands on it (the pot)"
        quality.append(
            f"masks: the hull at the table ({foot_z * 1e3:.0f} mm up) spreads over the table: "
            + "; ".join(problems)
            + f": the masks {verdict} (rim and width not trustworthy)"
        )
    summary["table_in_masks"] = bool(problems)
    return summary


# the rim found below the pot's top: the wall goes on above it. On seed 3032 (after the table was taken
# out of its masks) a bulge of the hull's foot bent the wall's line and the rim came out at 43 mm on a
# 100 mm pot (+56 mm above the rim), while the sections 10-20 mm over it were still the pot's: round
# (support 0.8-1.0), 93-96 % of the rim's radius, on its centre. Above a true rim stand soil, stem and
# leaves: no round section that wide
WALL_ABOVE_M = (0.010, 0.020)
MIN_WALL_SUPPORT = 0.75
MIN_WALL_RADIUS_SHARE = 0.85
MAX_WALL_CENTRE_SHIFT_M = 0.005
# fresh seed 3055: the wall bitten (sections 28-60 mm not round, support 0.1-0.5), the rim found at 26 mm
# of 100 (+74 mm, trusted); the sections 10-20 mm over it held 105-110 % of the rim circle's area; over
# true rims 26-60 % (3032: 26 % at +10 mm; 3055's own rim: 60 % and 30 %)
MIN_WALL_AREA_SHARE = 0.85


def check_wall_above_rim(hull, pot) -> list[str]:
    """Problems (empty when none) of a rim whose pot wall continues above it in ``hull`` (the strict
    hull the pot was found in, host.pot): every section ``WALL_ABOVE_M`` over the rim a circle of at
    least ``MIN_WALL_RADIUS_SHARE`` of the rim's radius on the rim's centre, or (a wall bitten by a
    mask that lost part of it in a view: not round) of at least ``MIN_WALL_AREA_SHARE`` of the rim
    circle's area."""
    from host.pot import slice_circles

    rows = slice_circles(hull)
    grid = hull.grid
    radius = 0.5 * pot.top_diameter
    round_share, area_share = [], []
    for dz in WALL_ABOVE_M:
        k = int(round((pot.rim_z + dz - grid.origin[2]) / grid.spacing))
        if not 0 <= k < len(rows):
            return []
        area_share.append(float((grid.field[:, :, k] > 0).sum()) * grid.spacing**2 / (np.pi * radius**2))
        row = rows[k]
        shift = None if row is None else float(np.hypot(*(np.subtract(row.centre, pot.centre_xy))))
        if (
            row is not None
            and row.support >= MIN_WALL_SUPPORT
            and row.radius >= MIN_WALL_RADIUS_SHARE * radius
            and shift <= MAX_WALL_CENTRE_SHIFT_M
        ):
            round_share.append(row.radius / radius)
    span = f"sections {WALL_ABOVE_M[0] * 1e3:.0f}-{WALL_ABOVE_M[1] * 1e3:.0f} mm higher"
    if len(round_share) == len(WALL_ABOVE_M):
        found = f"{span} are round, {min(round_share):.0%}-{max(round_share):.0%} of its radius"
    elif min(area_share) >= MIN_WALL_AREA_SHARE:
        found = f"{span} hold {min(area_share):.0%}-{max(area_share):.0%} of the rim circle's area"
    else:
        return []
    return [
        f"pot: its wall goes on above the rim found at {pot.rim_z * 1e3:.0f} mm ({found}): the rim is not the pot's top"
    ]


# the plant's top in the masks against the hull's: the hull lies inside every mask, so its outline's
# highest pixel in a view is at most the mask's; where other views' masks carved the top (a thin upper
# leaf tip lost in some of them), the masks reach above the hull's outline in the views that kept it.
# Fresh seed 3096: the hull's top 7.6 mm under the plant's, trusted. The rise is measured in the hull's
# column range only (a speck elsewhere in a mask is no top) and in metres of height at the top, from
# the reported top: the hull's own (its inflated surface stands a voxel, 2 mm, higher and hid that
# much of every rise: 3172 and 3216 read 0.0 mm in every view, 0.4-1.7 mm against the hull's own top)
# or, posed, the top the silhouettes placed (0.0-0.1 mm there)
TOP_RISE_M = 0.003  # the plant height's goal
MIN_TOP_VIEWS_SHARE = 0.25  # of the views whose masks reach that far above the hull's outline


def check_top_in_masks(
    vertices, masks: dict, poses: dict, matrix, quality: list[str], inflation: float = 0.0, top=None
) -> dict:
    """Per view, how far the mask reaches above the outline of the plant's reported top (metres of
    height at its highest point); flagged when over ``TOP_RISE_M`` in at least ``MIN_TOP_VIEWS_SHARE``
    of the views. ``vertices`` is the hull's surface ``inflation`` outside the hull (taken off: the
    masks are compared with the hull's own top, as its height is), ``top`` (a point, or None) the top
    the silhouettes placed above it (host.turntable_top: the posed plant's height)."""
    if isinstance(inflation, bool) or not isinstance(inflation, (int, float, np.integer, np.floating)):
        raise ValueError(f"check_top_in_masks: inflation must be a number (metres), got {inflation!r}")
    inflation = float(inflation)
    if not np.isfinite(inflation) or inflation < 0:
        raise ValueError(f"check_top_in_masks: inflation must be a finite length >= 0, got {inflation}")
    outline = np.asarray(vertices, np.float64) - [0.0, 0.0, inflation]
    if top is not None:
        top = np.asarray(top, np.float64)
        if top.shape != (3,) or not np.isfinite(top).all():
            raise ValueError(f"check_top_in_masks: top must be 3 finite numbers, got {top}")
        outline = np.vstack([outline, top])
    rises = top_rises(outline, masks, poses, matrix)
    if not rises:
        return {"views": 0}
    values = np.array(list(rises.values()))
    high = int((values > TOP_RISE_M).sum())
    summary = {
        "views": len(values),
        "median_rise_mm": round(float(np.median(values)) * 1e3, 2),
        "max_rise_mm": round(float(values.max()) * 1e3, 2),
        "views_over_goal": high,
    }
    if high >= max(2, MIN_TOP_VIEWS_SHARE * len(values)):
        quality.append(
            f"height: the masks reach more than {TOP_RISE_M * 1e3:.0f} mm above the hull's top in {high} of "
            f"{len(values)} views (median {summary['median_rise_mm']:.1f} mm, up to "
            f"{summary['max_rise_mm']:.1f} mm): the hull carved the plant's top, its height is low"
        )
    return summary


def top_rises(vertices, masks: dict, poses: dict, matrix) -> dict[str, float]:
    """Per view (those that see the top), how far its mask reaches above the outline of ``vertices``
    in their column range, in metres of height at their highest point."""
    from host.turntable_masks import project

    rises = {}
    for name, pose in poses.items():
        uv, depth = project(np.asarray(vertices, np.float64), pose, matrix)
        mask = np.asarray(masks[name], bool)
        height, width = mask.shape
        inside = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
        if not inside.any():
            continue
        top = int(np.argmin(np.where(inside, uv[:, 1], np.inf)))
        left, right = int(np.floor(uv[inside, 0].min())), int(np.ceil(uv[inside, 0].max())) + 1
        rows = np.flatnonzero(mask[:, max(left, 0) : min(right, width)].any(axis=1))
        # pixels per metre of height at the top (a view from above sees a height foreshortened)
        raised, _ = project(np.asarray(vertices, np.float64)[top : top + 1] + [0.0, 0.0, 0.001], pose, matrix)
        per_m = float(uv[top, 1] - raised[0, 1]) / 0.001
        if len(rows) and per_m > 0.1 * float(matrix[1][1]):
            rises[name] = max(float(uv[top, 1] - rows[0]), 0.0) / per_m
    return rises
