"""Each fruit's radius from its two measurements, the keyframes' depth and its colour outline, weighed by
their own spreads; the run's expected volume error from evidence only.

Each method's precision is read from the run itself: the fruit seen from both aisles give two radii per
method (one per side), and the robust SD of their difference / sqrt(2) is one side's error. The two methods
on the same fruit then show what neither can alone, a bias one of them has: the median of (depth -
outline) over the fruit. The combined radius is the inverse-variance mean; its expected error is its own
SD plus the share of the methods' disagreement it may carry (the larger weight x |median difference|),
so a bias is never assumed away, and no figure is taken from a tuning seed. A fruit whose two radii differ
by more than three times their joint SD (after the run's median difference) is flagged.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

MIN_PAIRS = 5  # fruit seen from both sides (or by both methods) before a spread is read from them
DISAGREE_SIGMAS = 3.0


def robust_sd(x: np.ndarray) -> float:
    return 1.4826 * float(np.median(np.abs(x - np.median(x))))


def side_precision(diffs: list[float]) -> float | None:
    """One side's radius error (m) from the sides' differences; None with too few."""
    return robust_sd(np.asarray(diffs)) / math.sqrt(2) if len(diffs) >= MIN_PAIRS else None


def combine(fruits: list, depth: list[float | None], outline: list[dict | None], depth_sides: list[float],
            ) -> dict[str, Any]:  # fmt: skip
    """Set each fruit's radius from its measurements; return the run's evidence (module doc)."""
    outline_sides = [o["side_m"][0] - o["side_m"][1] for o in outline if o and None not in o["side_m"]]
    sd_depth, sd_outline = side_precision(depth_sides), side_precision(outline_sides)
    both = [(d, o["radius_m"]) for d, o in zip(depth, outline, strict=True) if d is not None and o]
    offset = float(np.median([d - o for d, o in both])) if len(both) >= MIN_PAIRS else 0.0
    expected, weights = [], []
    for f, d, o in zip(fruits, depth, outline, strict=True):
        got = _one(f, d, o, sd_depth, sd_outline, offset)
        if got is not None:
            expected.append(got[0])
            weights.append(got[1])
    record = {
        "fruit_seen_from_both_sides": len(depth_sides),
        "outline_fruit": sum(1 for o in outline if o),
        "outline_seen_from_both_sides": len(outline_sides),
        "depth_side_sd_mm": None if sd_depth is None else round(1000 * sd_depth, 2),
        "outline_side_sd_mm": None if sd_outline is None else round(1000 * sd_outline, 2),
        "depth_minus_outline_mm": round(1000 * offset, 2) if len(both) >= MIN_PAIRS else None,
    }
    if not expected or (sd_depth is None and sd_outline is None):
        return record
    bias = float(np.mean(weights)) * abs(offset)
    err = np.asarray(expected) + bias
    record["disagreement_share_mm"] = round(1000 * bias, 2)
    record["expected_volume_error_pct"] = round(100 * float(np.mean(3 * err / 0.0265)), 1)
    return record


def _one(f, d, o, sd_depth, sd_outline, offset) -> tuple[float, float] | None:
    """Fruit ``f`` takes the weighted radius; (its expected |radius error|, the larger weight) or None."""
    meas = []
    if d is not None and sd_depth is not None:
        meas.append((d, sd_depth))
    if o is not None:
        sd = max(o["sd_m"], sd_outline or 0.0)
        meas.append((o["radius_m"], sd))
    if not meas:
        return None
    w = np.array([1 / s**2 for _r, s in meas])
    r = float(sum(wi * m[0] for wi, m in zip(w, meas, strict=True)) / w.sum())
    sd = 1 / math.sqrt(w.sum())
    f.outline_radius_m = None if o is None else o["radius_m"]
    f.radius_m = float(np.clip(r, 0.019, 0.035))
    if len(meas) == 2 and abs(d - o["radius_m"] - offset) > DISAGREE_SIGMAS * math.hypot(
        meas[0][1], meas[1][1]
    ):
        f.trustworthy = False
        f.reasons.append(
            f"depth radius {1000 * d:.1f} mm and outline radius {1000 * o['radius_m']:.1f} mm disagree"
        )
    return math.sqrt(2 / math.pi) * sd, float(w.max() / w.sum())
