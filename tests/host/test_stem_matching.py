"""Matching measured stems to the simulated truth, and how far a failed column reaches: a doubtful fit
a few mm off its stem's axis is that stem's (not a stem where there is none), and two stems side by
side that formed one failed column are both inside its failure (fresh seeds 3327 and 3334)."""

from __future__ import annotations

import numpy as np

from bench.robustness.stems import _inside_failure
from host.stems import axis_distance_m, match_to_truth
from host.stems.cloud import column_reach_m

UPRIGHT = np.eye(4)  # world = camera frame; stems along the camera's y axis (image up/down)


def _stem(name: str, x: float, z: float, diameter_m: float) -> dict:
    return {
        "name": name,
        "axis_point_m": [x, 0.0, z],
        "axis_direction": [0.0, 1.0, 0.0],
        "diameter_m": diameter_m,
    }


TRUTH = [_stem("thin", 0.0, 0.44, 0.010), _stem("thick", 0.10, 0.40, 0.030)]


def test_axis_distance_is_measured_across_the_axis():
    assert abs(axis_distance_m([0.003, 0.5, 0.444], TRUTH[0], UPRIGHT) - 0.005) < 1e-9


def test_a_fit_off_its_axis_by_more_than_the_match_radius_is_matched_where_the_circles_overlap():
    off = [0.0106, 0.1, 0.44]  # 10.6 mm beside the 10 mm stem (seed 3327: a 14.1 mm flagged fit)
    assert match_to_truth([off], TRUTH, UPRIGHT) == [None]  # the point match alone misses it
    assert match_to_truth([off], TRUTH, UPRIGHT, radii_m=[0.007]) == [TRUTH[0]]
    far = [0.05, 0.1, 0.42]  # 50 mm from both: overlaps neither section
    assert match_to_truth([far], TRUTH, UPRIGHT, radii_m=[0.007]) == [None]
    # between two stems the one whose section the circle overlaps most wins
    assert match_to_truth([[0.09, 0.1, 0.40]], TRUTH, UPRIGHT, radii_m=[0.006]) == [TRUTH[1]]


def _cylinder(x: float, z: float, radius: float, rng) -> np.ndarray:
    angle = rng.uniform(np.pi, 2 * np.pi, 3000)  # the half the camera sees
    height = rng.uniform(0.02, 0.12, 3000)
    return np.column_stack([x + radius * np.cos(angle), 0.2 - height, z + radius * np.sin(angle)])


def test_a_failed_column_of_two_stems_reaches_both_and_flags_both():
    rng = np.random.default_rng(3)
    up = np.array([0.0, -1.0, 0.0])
    pair = np.vstack([_cylinder(0.076, 0.377, 0.0093, rng), _cylinder(0.12, 0.406, 0.0155, rng)])
    reach = column_reach_m(pair, up)
    assert 0.06 < reach < 0.10  # both stems and the gap between them (seed 3334: 67 mm)
    one = column_reach_m(_cylinder(0.0, 0.4, 0.01, rng), up)
    assert 0.015 < one < 0.025
    truth = [_stem("a", 0.076, 0.377, 0.0187), _stem("b", 0.12, 0.406, 0.031), _stem("c", -0.06, 0.36, 0.015)]
    failure = {"centre_m": pair.mean(axis=0).tolist(), "width_m": reach}
    assert [_inside_failure(failure, stem, UPRIGHT) for stem in truth] == [True, True, False]
    narrow = {
        "centre_m": [0.076, 0.1, 0.377],
        "width_m": 0.02,
    }  # one stem's failure: its neighbour is not in it
    assert [_inside_failure(narrow, stem, UPRIGHT) for stem in truth] == [True, False, False]
