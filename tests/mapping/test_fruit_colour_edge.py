"""The fruit the colour gate hides (host.mapping.fruit_colour_edge) on synthetic fused clouds: counted fruit
that show under 30 % fruit colour on their surface (an unripe green near the foliage's) are the edge, each
standing for one likely missed, and past 5 % of the count they flag it; ripe fruit, fruit the gate sees
mostly, and fruit with too few points on their sphere to tell are not the edge."""

from __future__ import annotations

import numpy as np
import pytest

from host.mapping import fruit, fruit_colour_edge, fruit_misses
from host.mapping.pipeline import _fruit_checks
from tests.mapping.test_fruit import _cap, _colours, _leaf

RED = (200, 40, 30)
LEAF = (60, 140, 50)
UNRIPE = (170, 200, 60)  # a pale green the gate tells from the leaves only on part of a fruit's surface


def _scene(rng, fruit_shares, n=400):
    """Leaves (the dominant colour) and fruit caps whose points are fruit-coloured with the given share
    (the rest take the leaves' colour, as an unripe fruit's green does at the gate); the counted fruit."""
    parts, cols, counted = [], [], []
    for k in range(16):
        p = _leaf(rng, (0.1 * k, -0.06, 0.2 + 0.05 * (k % 4)))
        parts.append(p)
        cols.append(_colours(rng, LEAF, len(p), 18))
    for i, (share, points) in enumerate(fruit_shares):
        c, r = np.array([0.09 * i, 0.0, 0.45 + 0.03 * (i % 2)]), 0.024 + 0.002 * (i % 3)
        p = _cap(rng, c, r, points)
        own = rng.random(len(p)) < share
        col = np.where(
            own[:, None],
            _colours(rng, RED if share > 0.9 else UNRIPE, len(p)),
            _colours(rng, LEAF, len(p), 18),
        )
        parts.append(p)
        cols.append(col)
        counted.append(fruit.Fruit(c, r, len(p), 0.001, 0.6, [0.0, 0.0, 0.0]))
    return np.concatenate(parts), np.concatenate(cols), counted


def _gate(cols):
    lab_pts = fruit.lab(cols)
    mean, cov = fruit.foliage_model(lab_pts)
    return fruit._mahalanobis2(lab_pts, mean, cov) > 16.0


def test_fruit_at_the_gate_edge_are_counted_as_likely_hidden_and_flag_the_count():
    rng = np.random.default_rng(7)
    shares = [(1.0, 400)] * 12 + [(0.2, 400)] * 3 + [(0.6, 400)] * 2
    pts, cols, counted = _scene(rng, shares)
    edge = fruit_colour_edge.colour_edge(pts, _gate(cols), counted)
    assert edge["colour_edge_fruit"] == 3 and edge["expected_hidden"] == 3, edge
    assert 0.1 < edge["least_share"] < 0.3, edge
    check = fruit_misses.count_check(len(counted), {}, [], [], edge)
    assert not check["passed"] and check["hidden_by_colour"] == 3
    assert check["probable_missed_fraction"] == pytest.approx(3 / 17, abs=1e-3)
    assert "colour gate" in check["why"] and "\n" not in check["why"]
    checks = {c["check"]: c for c in _fruit_checks(counted, {"count_check": check}, 0)}
    assert not checks["fruit_count_complete"]["passed"]


def test_a_ripe_row_and_a_mostly_seen_unripe_fruit_pass():
    rng = np.random.default_rng(8)
    pts, cols, counted = _scene(rng, [(1.0, 400)] * 14 + [(0.7, 400)] * 3)
    edge = fruit_colour_edge.colour_edge(pts, _gate(cols), counted)
    assert edge["colour_edge_fruit"] == 0, edge
    check = fruit_misses.count_check(len(counted), {}, [], [], edge)
    assert check["passed"] and check["probable_missed_fraction"] == 0.0


def test_one_edge_fruit_in_a_large_count_stays_within_the_goal():
    rng = np.random.default_rng(9)
    pts, cols, counted = _scene(rng, [(1.0, 300)] * 24 + [(0.2, 300)])
    edge = fruit_colour_edge.colour_edge(pts, _gate(cols), counted)
    assert edge["colour_edge_fruit"] == 1, edge
    assert fruit_misses.count_check(len(counted), {}, [], [], edge)["passed"]  # 1 of 25: 4 %


def test_a_fruit_with_too_few_points_on_its_sphere_gives_no_share():
    rng = np.random.default_rng(10)
    pts, cols, counted = _scene(rng, [(1.0, 400)] * 6 + [(0.1, 25)])
    shares = fruit_colour_edge.surface_shares(pts, _gate(cols), counted)
    assert shares[-1] is None and all(s is not None and s > 0.9 for s in shares[:-1]), shares
    assert fruit_colour_edge.colour_edge(pts, _gate(cols), counted)["colour_edge_fruit"] == 0
    assert fruit_colour_edge.colour_edge(pts, _gate(cols), [])["expected_hidden"] == 0
