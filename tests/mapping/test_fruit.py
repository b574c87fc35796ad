"""Fruit finding on a synthetic fused cloud: a truss of touching fruit splits into its fruit (red and a
green one whose colour is close to the leaves'), leaves and a stem give no fruit, a mostly hidden fruit is
left out and shows up as fruit-coloured points on no counted fruit; the visible-fruit truth ignores views
from beyond the map's range."""

from __future__ import annotations

import math

import numpy as np
import pytest

from host.mapping import fruit
from host.mapping.evaluate import visible_fruit
from host.mapping.pipeline import _fruit_checks

CAMERA = np.array([0.0, -0.9, 0.5])  # the vehicle's side of the row (row frame: x along, y across, z up)


def _cap(rng, centre, radius, n, max_angle_deg=100.0, noise=0.0012):
    """Points of the part of a sphere within ``max_angle_deg`` of the direction to the camera."""
    centre = np.asarray(centre, float)
    axis = (CAMERA - centre) / np.linalg.norm(CAMERA - centre)
    u = rng.normal(size=(n * 4, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    u = u[u @ axis > math.cos(math.radians(max_angle_deg))][:n]
    return centre + u * (radius + rng.normal(0, noise, (len(u), 1)))


def _leaf(rng, centre, size=0.12, n=900):
    a, b = rng.uniform(-size / 2, size / 2, (2, n))
    p = np.column_stack([a, 0.01 * np.sin(8 * a), b]) + centre  # a gently waved blade facing the camera
    return p + rng.normal(0, 0.001, p.shape)


def _stem(rng, x, n=600):
    t, ang = rng.uniform(0, 0.9, n), rng.uniform(0, 2 * np.pi, n)
    return np.column_stack([x + 0.006 * np.cos(ang), 0.006 * np.sin(ang), t])


def _colours(rng, rgb, n, spread=12):
    return np.clip(np.asarray(rgb) + rng.normal(0, spread, (n, 3)), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def cloud():
    rng = np.random.default_rng(5)
    truss = [((0.30, 0.0, 0.40), 0.027, (200, 40, 30)), ((0.355, 0.004, 0.41), 0.024, (205, 50, 35)),
             ((0.33, -0.004, 0.345), 0.029, (150, 190, 80))]  # fmt: skip  # 3-9 mm apart; the last one green
    parts, cols = [], []
    for c, r, rgb in truss:
        p = _cap(rng, c, r, 500)
        parts.append(p)
        cols.append(_colours(rng, rgb, len(p)))
    hidden = _cap(rng, (0.9, 0.0, 0.5), 0.026, 60, max_angle_deg=25)  # a leaf hides all but its crown
    parts.append(hidden)
    cols.append(_colours(rng, (210, 45, 30), len(hidden)))
    for p in (_leaf(rng, (0.6, -0.05, 0.5)), _leaf(rng, (0.1, -0.06, 0.7)), _leaf(rng, (1.1, -0.05, 0.3)),
              _stem(rng, 0.5)):  # fmt: skip
        parts.append(p)
        cols.append(_colours(rng, (60, 140, 50), len(p), 18))
    path = np.column_stack([np.linspace(-0.5, 1.5, 50), np.full(50, -0.9), np.full(50, 0.5)])
    pts, cols = np.concatenate(parts), np.concatenate(cols)
    found, info = fruit.find_fruit(pts, cols, np.random.default_rng(0), path)
    return found, info, truss


def test_a_truss_splits_into_its_fruit_and_leaves_give_none(cloud):
    found, info, truss = cloud
    assert len(found) == 3, [f.centre for f in found]
    for c, r, _rgb in truss:
        near = min(found, key=lambda f: np.linalg.norm(f.centre - c))
        assert np.linalg.norm(near.centre - c) < 0.004
        assert abs(near.radius_m - r) < 0.0015
        assert near.trustworthy and near.coverage > 0.45
    assert info["seeds"] >= 3 and all(abs(f.centre[0] - 0.9) > 0.05 for f in found)


def test_a_crown_left_over_is_no_probable_miss(cloud):
    """A leaf hides all of a fruit but its crown (60 points): too little to be a fruit-shaped cluster, so
    the count stands (tests/mapping/test_fruit_misses.py: a whole missed fruit is recovered or flagged)."""
    found, info, _truss = cloud
    assert 0.8 < info["candidates_explained"] < 0.99  # the hidden fruit's crown lies on no counted fruit
    checks = {c["check"]: c for c in _fruit_checks(found, dict(info), 0)}
    count = checks["fruit_count_complete"]
    assert count["passed"] and count["probable_misses_left"] == 0 and count["recovered"] == 0, count
    assert checks["fruit_support"]["passed"] and checks["fruit_volume"]["passed"]
    pinned = [fruit.Fruit(np.zeros(3), 0.030, 200, 0.001, 0.6, [0, 0, 0]) for _ in range(3)]
    assert not {c["check"]: c for c in _fruit_checks(pinned, info, 0)}["fruit_volume"]["passed"]


def test_a_view_from_beyond_the_map_range_does_not_make_a_fruit_visible():
    truth = {"fruits": [{"id": 0, "centre_m": [0.0, 0.0, 2.0], "radius_m": 0.025},
                        {"id": 1, "centre_m": [0.1, 0.0, 1.0], "radius_m": 0.025}]}  # fmt: skip
    meta = {"ground_truth": {"cam_to_world": np.eye(4).tolist(), "fruit_pixels": {"0": 5, "1": 40}}}
    # fruit 0: 5 px at 2 m is most of its disc, but beyond the TSDF's 1.6 m and under 12 px
    assert visible_fruit(truth, [meta], 192.0) == {1}
    assert visible_fruit(truth, [meta], 192.0, depth_max_m=2.5) == {1}  # still too few pixels
