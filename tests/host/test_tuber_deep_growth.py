"""A tuber mask grown deeply towards its points is judged on the final masks (host.tuber_bites.
judge_deep_growth): the growth's flag is withdrawn where the other views' hull holds what it added,
and kept where it added what no other view sees (table taken for the object)."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from host.tuber_bites import growth_held_share, judge_deep_growth
from host.turntable_masks import _grow_and_check
from tests.host.test_tuber_bites import MATRIX, SHAPE, _bitten, _surface_points, sphere_views

DEEP = "masks: a mask had to grow 12 px to hold the object's sparse points (> 6 px): the colours ..."
OTHER = "silhouettes: something else"


@pytest.fixture(scope="module")
def sphere():
    return sphere_views()


def _report(grown: dict) -> SimpleNamespace:
    return SimpleNamespace(problems=[DEEP, OTHER], deep_growth=grown, deep_growth_problem=DEEP)


def test_a_growth_the_other_views_hold_is_not_flagged(sphere):
    poses, masks = sphere
    added = masks["v03"] & ~_bitten(masks["v03"])  # the bite the growth filled back
    assert added.sum() > 200
    report = _report({"v03": added})
    share = judge_deep_growth(report, masks, poses, MATRIX, _surface_points())
    assert share >= 0.95
    assert report.problems == [OTHER]


def test_a_growth_onto_the_table_stays_flagged(sphere):
    poses, masks = sphere
    ys, xs = np.nonzero(masks["v03"])
    blob = np.zeros(SHAPE, np.uint8)
    cv2.circle(blob, (int(xs.max()) + 14, int(ys.mean())), 10, 1, -1)  # table beside it
    added = (blob > 0) & ~masks["v03"]
    final = dict(masks)
    final["v03"] = masks["v03"] | added
    report = _report({"v03": added})
    share = judge_deep_growth(report, final, poses, MATRIX, _surface_points())
    assert share < 0.5
    assert report.problems == [DEEP, OTHER]


def test_no_deep_growth_or_too_few_views_judge_nothing(sphere):
    poses, masks = sphere
    report = _report({})
    assert judge_deep_growth(report, masks, poses, MATRIX, _surface_points()) is None
    assert report.problems == [DEEP, OTHER]
    few = {n: masks[n] for n in list(masks)[:4]}
    assert growth_held_share(few, {"v00": masks["v00"]}, poses, MATRIX, _surface_points()) is None


def test_bad_inputs_are_refused_with_one_line(sphere):
    poses, masks = sphere
    points = _surface_points()
    points[0, 2] = np.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        growth_held_share(masks, {"v03": masks["v03"]}, poses, MATRIX, points)
    with pytest.raises(ValueError, match="camera matrix"):
        growth_held_share(masks, {"v03": masks["v03"]}, poses, np.eye(2), _surface_points())
    with pytest.raises(ValueError, match="voxel_m"):
        growth_held_share(masks, {"v03": masks["v03"]}, poses, MATRIX, _surface_points(), voxel_m=-1.0)


def test_the_growth_check_hands_its_deep_growth_on():
    """_grow_and_check keeps, per view grown deeper than 6 px, what the growth added, and the problem
    it raised, for the judge on the final masks."""
    shape, centre = (200, 200), (100, 100)
    yy, xx = np.indices(shape)
    truth = np.hypot(xx - centre[0], yy - centre[1]) <= 60
    bitten = truth & ~(np.hypot(xx - 164, yy - 100) <= 16)  # a bite 12 px deep
    angle = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    rim = np.stack([centre[0] + 58 * np.cos(angle), centre[1] + 58 * np.sin(angle)], axis=1)
    names = [f"v{i}" for i in range(5)]
    masks = {n: (bitten if i == 0 else truth) for i, n in enumerate(names)}
    everything = {n: np.ones(shape, bool) for n in names}
    no_light_box = {n: np.zeros(shape, bool) for n in names}
    report = _grow_and_check(masks, {n: rim for n in names}, everything, everything, no_light_box, local=True)
    assert report.most_grown_px > 6, report
    assert report.deep_growth_problem in report.problems
    assert set(report.deep_growth) == {"v0"}
    added = report.deep_growth["v0"]
    assert added.sum() > 100 and not (added & bitten).any()
