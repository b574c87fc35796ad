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

__all__ = ["check_sparse_outside_hull"]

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
