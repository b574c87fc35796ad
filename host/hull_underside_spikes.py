"""Narrow spikes hanging under a held object's closed bottom (host.hull_underside).

Closing the unseen cap carves only the columns no view sees; two kinds of hull hang below the closed
bottom just outside them, and each sets the thickness by itself:

- the pin's stub: the masks open the pin away (a 3 mm rod), but not where it meets the flesh, so a
  fillet a few millimetres wide stays in every view's silhouette and the hull keeps a stub under the
  bottom (held tuning seed 3260: 4.3 mm below the true bottom, thickness +4.5 mm);
- the cone's ridges: next to the cap, where two views' lowest tangent planes meet, the cone's edges
  are seen by their neighbours at a few degrees, so they are no unseen columns (tuning seeds 3280,
  3426: ridges 3-4 mm below the closure, thickness +4.7 / +3.5 mm).

A skin cannot hang narrower than a ball of a few millimetres (a tuber's bumps are wider than the
pin's head); a ball rolled under the bottom (a grey opening of the bottom's depth with a spherical
element) stops at every skin and leaves the stub and the ridges below it. Those are lifted to where
the ball reaches. The sides are left alone: next to the outline the bottom's height field turns
vertical and a ball would shave the silhouettes' own sides.
"""

from __future__ import annotations

from numbers import Real

import numpy as np
from scipy.ndimage import distance_transform_edt, grey_opening

__all__ = ["MIN_SPIKE_M", "SPIKE_BALL_M", "spike_lift"]

# the ball: as wide as the pin (3 mm) with its fillet, narrower than any bump of a skin; a 3 mm ball
# shaved more of the faceted bottom round the cap (held tuning seeds 3422 / 3426: volume -0.22 / -0.21 %
# against -0.14 / -0.16 % at 2 mm, the same thickness to 0.2 mm)
SPIKE_BALL_M = 0.002
# ... and only what hangs deeper than this under it: the cone's facets meet in shallow edges the ball
# trims by a few tenths everywhere round the cap, flesh the masks already cut (those columns lay 0.4-0.7
# mm above the true bottom before); a stub or a ridge hangs 1-4 mm (3422: thickness +0.97 -> -0.33 mm,
# volume -1.73 -> -1.76 %; 3426: +3.48 -> +0.09 mm, -3.03 -> -3.11 %)
MIN_SPIKE_M = 0.0005


def spike_lift(
    bottom: np.ndarray, spacing: float, ball_m: float = SPIKE_BALL_M, min_spike_m: float = MIN_SPIKE_M
) -> np.ndarray:
    """Per column, how far (metres, >= 0) to lift the bottom ``bottom`` (heights, NaN: empty column)
    so that a ball of radius ``ball_m`` rolled under it touches every column; zero where it does or
    hangs less than ``min_spike_m`` below the ball, and within the ball's radius of the outline."""
    sizes = (spacing, ball_m, min_spike_m)
    if (
        not all(isinstance(v, Real) and not isinstance(v, bool) and np.isfinite(v) and v >= 0 for v in sizes)
        or not spacing * ball_m
    ):
        raise ValueError(f"spike_lift needs a positive spacing and ball and a finite depth, got {sizes!r}")
    valid = np.isfinite(bottom)
    if not valid.any():
        return np.zeros(bottom.shape)
    radius = max(1, int(round(ball_m / spacing)))
    dy, dx = np.mgrid[-radius : radius + 1, -radius : radius + 1]
    reach = (dx * dx + dy * dy) * spacing**2
    footprint = dx * dx + dy * dy <= radius * radius
    cap = np.where(footprint, np.sqrt(np.maximum(ball_m**2 - reach, 0.0)), 0.0)
    depth = np.where(valid, -bottom, -np.inf)  # the lowest bottom is the highest depth
    floor = float(np.nanmin(-bottom[valid])) - 1.0  # empty columns: far above, yet finite
    opened = grey_opening(np.where(valid, depth, floor), footprint=footprint, structure=cap)
    inner = distance_transform_edt(valid) > radius + 2
    lift = np.where(valid & inner, np.maximum(depth - opened, 0.0), 0.0)
    return np.where(lift > min_spike_m, lift, 0.0)
