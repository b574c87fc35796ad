"""Each fruit's radius from its two measurements, the keyframes' depth and its colour outline, weighed by
their own spreads; the run's expected volume error from evidence only.

Each method's precision is read from the run itself: the fruit seen from both aisles give two radii per
method (one per side), and the robust SD of their difference / sqrt(2) is one side's error. The two methods
on the same fruit then show what neither can alone: a bias one of them has (the median of depth -
outline over the fruit), and the error a fruit's two sides share (the methods' per-fruit disagreement
beyond what the side spreads explain scales both SDs up, never down). The combined radius is the
inverse-variance mean; its expected |error| is that of a normal with its SD about the share of the
methods' median disagreement it carries (the split of that bias between the methods is unknown: taken
uniform, see :func:`_one`), so a bias is never assumed away, and no figure is taken from a tuning seed.
(Before: the side SDs alone and the larger weight x the whole disagreement; on tuning seeds 11, 21 and
31 that expected 10.6 / 9.0 / 5.8 % against true 5.9 / 6.3 / 6.3 %, flagging two good volumes.) A fruit whose two radii differ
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
    scale = _disagreement_scale([d - o for d, o in both], offset, sd_depth, sd_outline)
    expected, spread, shares, disagreeing = [], [], [], 0
    for f, d, o in zip(fruits, depth, outline, strict=True):
        got = _one(f, d, o, sd_depth, sd_outline, offset)  # weighed by the side spreads' ratio
        if got is not None:
            disagreeing += got[2]
            shares.append(got[1] * (abs(d - o["radius_m"]) if got[2] else abs(offset)))
            mean_abs = _expected_abs(scale * got[0], shares[-1])
            expected.append(mean_abs / max(f.radius_m, 1e-3))
            # |e|'s own variance, E e^2 - (E|e|)^2: the row's mean error scatters by it over the fruit
            spread.append(
                max((scale * got[0]) ** 2 + shares[-1] ** 2 - mean_abs**2, 0.0) / max(f.radius_m, 1e-3) ** 2
            )
    record = {
        "fruit_seen_from_both_sides": len(depth_sides),
        "outline_fruit": sum(1 for o in outline if o),
        "outline_seen_from_both_sides": len(outline_sides),
        "depth_side_sd_mm": None if sd_depth is None else round(1000 * sd_depth, 2),
        "outline_side_sd_mm": None if sd_outline is None else round(1000 * sd_outline, 2),
        "depth_minus_outline_mm": round(1000 * offset, 2) if len(both) >= MIN_PAIRS else None,
        "disagreement_scale": round(scale, 3),
        "fruit_radii_disagreeing": disagreeing,
    }
    if not expected or (sd_depth is None and sd_outline is None):
        return record
    record["disagreement_share_mm"] = round(1000 * float(np.mean(shares)), 2)
    mean, se = 3 * float(np.mean(expected)), 3 * math.sqrt(sum(spread)) / len(spread)
    record["expected_volume_error_pct"] = round(100 * mean, 2)
    record["expected_volume_error_se_pct"] = round(100 * se, 2)
    record["expected_volume_error_bound_pct"] = round(100 * (mean + se), 2)
    return record


def _disagreement_scale(diffs: list[float], offset: float, sd_depth: float | None, sd_outline: float | None,
                        ) -> float:  # fmt: skip
    """How much more the two methods disagree on a fruit than their side spreads explain (>= 1).

    A side difference sees only the error that differs between the aisles; an error a fruit's two sides
    share (its shape behind a leaf, a truss neighbour's shadow) is in its radius all the same, and shows
    where the two methods disagree on the fruit. Their mean |disagreement| (about the run's median,
    heavy tails included) as a normal SD, against what the side spreads predict, scales both SDs."""
    if len(diffs) < MIN_PAIRS or sd_depth is None or sd_outline is None:
        return 1.0
    seen = float(np.mean(np.abs(np.asarray(diffs) - offset))) / math.sqrt(2 / math.pi)
    return max(1.0, seen / math.hypot(sd_depth, sd_outline))


def _expected_abs(sd: float, bias_rms: float) -> float:
    """E|e| of a normal error with SD ``sd`` about a mean of size ``bias_rms``."""
    if sd <= 0:
        return bias_rms
    z = bias_rms / sd
    return sd * math.sqrt(2 / math.pi) * math.exp(-(z**2) / 2) + bias_rms * math.erf(z / math.sqrt(2))


def _one(f, d, o, sd_depth, sd_outline, offset) -> tuple[float, float, bool] | None:
    """Fruit ``f`` takes the weighted radius; (its radius SD, its share of the methods' disagreement,
    whether its own methods disagree) or None. The disagreement is a bias of one method or of both in an
    unknown split lambda : 1 - lambda; taken uniform, the weighted radius carries (lambda - w_outline) of
    it, RMS sqrt(1/3 - w + w^2); a fruit with one method carries lambda of it, RMS 1/sqrt(3). A fruit
    whose two radii disagree beyond their noise shows that one method failed on it (a leaf or a neighbour
    in the outline, a depth fit held at its bound): it carries its own disagreement, not the run's median,
    weighted as if the method it leans on failed (which one did is unknown; an outline that swallowed a
    neighbour is the commoner fault and also the heavier-weighted method)."""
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
    if len(meas) < 2:
        return sd, 1 / math.sqrt(3), False
    disagree = abs(d - o["radius_m"] - offset) > DISAGREE_SIGMAS * math.hypot(meas[0][1], meas[1][1])
    if disagree:
        f.trustworthy = False
        f.reasons.append(
            f"depth radius {1000 * d:.1f} mm and outline radius {1000 * o['radius_m']:.1f} mm disagree"
        )
    w_out = float(w[1] / w.sum())
    if disagree:  # one method failed on it, maybe the heavier-weighted one: it carries that weight of it
        return sd, max(w_out, 1 - w_out), True
    return sd, math.sqrt(1 / 3 - w_out + w_out**2), False
