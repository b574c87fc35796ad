"""The fruit count's evidence of misses (host.mapping.fruit_misses) on synthetic fused clouds: a whole fruit
the seeded fits left out is recovered with its own verdict; one seen too partially to be refitted stays a
probable miss and, past 5 % of the count, flags the count; leftovers that are no fruit (a reddish leaf, the
far cap of a counted fruit, a crown of 60 points) are not taken for misses; a fit the merge rule folded
into a fruit its centre lies outside of is evidence of a miss, a duplicate or a wedged fit is not."""

from __future__ import annotations

import numpy as np
import pytest

from host.mapping import fruit, fruit_misses
from host.mapping.pipeline import _fruit_checks
from tests.mapping.test_fruit import _cap, _colours, _leaf

RED = (200, 40, 30)
LEAF = (60, 140, 50)


def _row(rng, fruit_centres, extra=()):
    """A cloud of leaves (the dominant colour) and red fruit caps facing the camera, plus ``extra``
    (points, rgb) parts; the fruit's true (centre, radius) alongside."""
    parts, cols, true = [], [], []
    for i, c in enumerate(fruit_centres):
        r = 0.024 + 0.002 * (i % 3)
        p = _cap(rng, c, r, 400)
        parts.append(p)
        cols.append(_colours(rng, RED, len(p)))
        true.append((np.asarray(c, float), r))
    for k in range(12):
        p = _leaf(rng, (0.1 * k, -0.06, 0.2 + 0.05 * (k % 4)))
        parts.append(p)
        cols.append(_colours(rng, LEAF, len(p), 18))
    for p, rgb in extra:
        parts.append(p)
        cols.append(_colours(rng, rgb, len(p)))
    return np.concatenate(parts), np.concatenate(cols), true


def _counted(true):
    """Fruit as the seeded fits would have counted them (exact)."""
    return [fruit.Fruit(c, r, 300, 0.001, 0.6, [0.0, 0.0, 0.0]) for c, r in true]


def _candidates(cols):
    lab_pts = fruit.lab(cols)
    mean, cov = fruit.foliage_model(lab_pts)
    return lab_pts, np.flatnonzero(fruit._mahalanobis2(lab_pts, mean, cov) > 16.0)


CENTRES = [(0.08 * k, 0.0, 0.45 + 0.03 * (k % 2)) for k in range(12)]


def test_a_whole_fruit_left_out_is_recovered_with_its_own_verdict():
    rng = np.random.default_rng(3)
    pts, cols, true = _row(rng, CENTRES)
    lab_pts, cand = _candidates(cols)
    counted = _counted(true[:7] + true[8:])  # the seeded fits missed fruit 7
    found, record = fruit_misses.recover(pts, lab_pts, cand, counted, rng, fruit.FIT_LIMITS)
    assert record["probable_misses"] == 1 and len(found) == 1, record
    f = found[0]
    assert f.found_by == "leftover" and f.row(0)["found_by"] == "leftover"
    assert np.linalg.norm(f.centre - true[7][0]) < 0.003 and abs(f.radius_m - true[7][1]) < 0.0015
    still, _ = fruit_misses.probable_misses(pts[cand], counted + found)
    check = fruit_misses.count_check(len(counted) + 1, record, still)
    assert check["passed"] and check["probable_misses_left"] == 0 and check["recovered"] == 1


def test_misses_too_partial_to_refit_flag_the_count_past_five_percent():
    """Two fruit seen as 60 deg caps (coverage 0.25: under the trusted bar a fruit found without a seed
    must meet) are not counted, stay probable misses, and 2 of 10 counted is over 5 %."""
    rng = np.random.default_rng(4)
    partial = [
        (_cap(rng, (0.3, 0.02, 0.7), 0.026, 160, max_angle_deg=60), RED),
        (_cap(rng, (0.6, 0.02, 0.7), 0.025, 160, max_angle_deg=60), RED),
    ]
    pts, cols, true = _row(rng, CENTRES[:10], partial)
    lab_pts, cand = _candidates(cols)
    counted = _counted(true)
    found, record = fruit_misses.recover(pts, lab_pts, cand, counted, rng, fruit.FIT_LIMITS)
    assert not found and record["probable_misses"] == 2, record
    still, _ = fruit_misses.probable_misses(pts[cand], counted)
    check = fruit_misses.count_check(len(counted), record, still)
    assert not check["passed"] and check["probable_missed_fraction"] == pytest.approx(0.2)
    assert "count is low" in check["why"] and len(check["left"]) == 2
    checks = {c["check"]: c for c in _fruit_checks(counted, {"count_check": check}, 0)}
    assert not checks["fruit_count_complete"]["passed"]


def test_leftovers_that_are_no_fruit_are_not_misses():
    """A reddish leaf (flat: no fruit-sized sphere), the far cap of a counted fruit beyond its fitted
    sphere (inside a counted fruit) and a 60-point crown (too few) leave the count complete."""
    rng = np.random.default_rng(5)
    c7, r7 = np.array(CENTRES[7]), 0.025
    far_cap = c7 + (r7 + 0.008) * _unit(_cap(rng, (0, 0, 0), 1.0, 150, max_angle_deg=40, noise=0) * -1)
    extra = [
        (_leaf(rng, (0.5, -0.05, 0.9), size=0.1, n=600), (150, 60, 40)),
        (far_cap, RED),
        (_cap(rng, (1.2, 0.0, 0.6), 0.026, 60, max_angle_deg=25), RED),
    ]
    pts, cols, true = _row(rng, CENTRES, extra)
    lab_pts, cand = _candidates(cols)
    counted = _counted(true)
    found, record = fruit_misses.recover(pts, lab_pts, cand, counted, rng, fruit.FIT_LIMITS)
    assert not found and record["probable_misses"] == 0, record
    assert record["leftover_clusters"] >= 1  # the leaf is a cluster, just not a sphere
    check = fruit_misses.count_check(len(counted), record, [])
    assert check["passed"] and check["probable_missed_fraction"] == 0.0


def _unit(p: np.ndarray) -> np.ndarray:
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def test_a_fit_merged_into_a_fruit_its_centre_lies_outside_of_is_evidence_of_a_miss():
    """Two fits of one fruit share a centre (3 mm apart): a duplicate, no evidence. A fit 35 mm from the
    kept one (a touching neighbour the 0.8 rule folded in) is; a fit wedged between two kept fruit is not
    (no fruit of its own); 1 such fit of 10 counted flags the count at 10 %."""

    def fit(x, points=300):
        return fruit.Fruit(np.array([x, 0.0, 0.5]), 0.025, points, 0.001, 0.6, [0.0, 0.0, 0.0])

    kept = [fit(0.0, 400), fit(0.3, 400), fit(0.35, 400)]
    duplicate, neighbour, wedged = fit(0.003), fit(0.035), fit(0.325)
    apart = fruit_misses.merged_apart([*kept, duplicate, neighbour, wedged], kept)
    assert apart == [neighbour]
    check = fruit_misses.count_check(10, {}, [], apart)
    assert not check["passed"] and check["merged_apart"] == 1 and "merged into a fruit" in check["why"]
    assert fruit_misses.count_check(30, {}, [], apart)["passed"]  # 1 of 30: 3.3 %
