"""What the rig's own evidence says about a held object's closed bottom (host.hull_underside).

The closure continues the ellipsoid of the seen lower half under the cap no view sees. Two figures
say whether the evidence supports that continuation:

- **silhouette overreach**: under the unseen cap the visual hull is made of the lowest silhouette
  rays' tangent planes, and the object touches every one of them (a silhouette is real evidence where
  the hull's bottom is tangent to a view ray). An ellipsoid that continues the object's shape stays
  inside those planes up to its own scatter on the seen skin; one that crosses them by much more says
  the bottom turns away from the seen curvature (a belly flattened above the silhouettes' contact:
  the strict case of tests/host/test_hull_underside_doubt.py, 0.87-1.65 mm over at a fit rms of
  0.1 mm; good held tuning seeds 3252 / 3254: 0.07 / 0.54 mm at 0.35 / 0.42 mm rms).
  Short of that, the crossing estimates the closed bottom's error (``ERROR_PER_OVERREACH``) where the
  closure is too deep. A closure that stays short of every plane is too shallow: its silhouettes would
  be smaller than the masks, so it is lowered until it meets them (``touch_silhouettes``), and so is
  each fit its doubt compares it with (on the commanded poses the seen lower half's ellipsoid stopped
  short on held tuning seeds 3402 / 3436 by 0.34 / 0.51 mm, its bottom 1.3 / 1.8 mm above the true
  one; lowered, volume -1.84 -> -1.26 % and -3.41 -> -2.43 %). Lowered, the bottom still stood 1-2.5
  mm above the true one (3402, 3436, 3271, fresh 3509): a closure short of the planes keeps the
  doubt of its fits as fitted, however well the lowered fits agree.
- **extrapolation**: how far the closed bottom lies below the lowest hull point some view sees. When
  the silhouettes refute the ellipsoid, nothing the rig has pins the bottom inside that range, so the
  range itself is the closed bottom's doubt (a flat bottom at the lowest seen point is as consistent
  with the evidence as the ellipsoid's).

A cut below the silhouettes' contact curve leaves every view unchanged (the same masks as the whole
ellipsoid's): no evidence can see it, only the ellipsoid prior closes it, and the docs say so.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "ERROR_PER_OVERREACH",
    "OVERREACH_PERCENTILE",
    "extrapolation_below_seen",
    "overreach_refutes",
    "silhouette_overreach",
    "touch_silhouettes",
]

OVERREACH_PERCENTILE = 95  # of the unseen columns: a few cells at the pin's stub or a ridge do not count
# the ellipsoid crosses the silhouettes' planes by more than this many times its rms on the seen skin ...
# (held tuning seeds: good closures 0.2-2.9 times, 3007 the highest; refuted 3018 7.2, the flat bottom 9.7)
OVERREACH_PER_RMS = 5.0
# ... and by more than this (a voxel's third: the hull's bottom is interpolated to a fraction of it)
MIN_OVERREACH_M = 0.0003
SEEN_PERCENTILE = 2  # the fitted points' lowest (extrapolation_below_seen)
# where they do not refute it, the closed bottom is off by about this many times the crossing (the lower
# surface and its tangent planes move together): 25 fits (margins 10-30 deg, lower two thirds) on held
# tuning seeds 3007, 3018, 3252, 3254, 3255 had bottom errors 0.8-1.7 (median 1.5) times their crossing
ERROR_PER_OVERREACH = 1.5


def silhouette_overreach(lower_z: np.ndarray, bottom: np.ndarray, unseen: np.ndarray) -> float:
    """How far (metres, the ``OVERREACH_PERCENTILE``-th percentile over the unseen columns) the
    closing surface ``lower_z`` reaches below the hull's bottom: positive where it crosses the
    silhouettes' tangent planes, negative where it stays above them (NaN columns: it misses them)."""
    reach = (bottom - lower_z)[unseen]
    reach = reach[np.isfinite(reach)]
    return float(np.percentile(reach, OVERREACH_PERCENTILE)) if len(reach) else 0.0


def overreach_refutes(overreach_m: float, fit_rms_m: float) -> bool:
    """Whether the silhouettes refute the closing ellipsoid (module doc)."""
    return overreach_m > max(MIN_OVERREACH_M, OVERREACH_PER_RMS * fit_rms_m)


def extrapolation_below_seen(closed_bottom_z: float, seen_z: np.ndarray) -> float:
    """How far the closed bottom lies below the seen hull points' lowest (their ``SEEN_PERCENTILE``-th
    percentile: a ridge of the cone or the pin's stub seen at a grazing angle is no skin; held seed
    3018 has fitted points 5 mm below its closed bottom); 0 without seen points."""
    return max(0.0, float(np.percentile(seen_z, SEEN_PERCENTILE)) - closed_bottom_z) if len(seen_z) else 0.0


def touch_silhouettes(
    lower_z: np.ndarray, bottom: np.ndarray, unseen: np.ndarray
) -> tuple[np.ndarray, float]:
    """(the closing surface, how far it was lowered): moved down until it meets the silhouettes' tangent
    planes under the cap when it stops short of them (its overreach negative). The object touches every
    one of those planes, so a closure short of all of them has silhouettes smaller than the masks."""
    short = -silhouette_overreach(lower_z, bottom, unseen)
    return (lower_z - short, short) if short > 0 else (lower_z, 0.0)
