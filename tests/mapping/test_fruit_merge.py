"""Issue 18f: a second seed on the same fruit is dropped, but truss neighbours whose fits interpenetrate a
little are both counted (flagged); a radius held at a bound is not vouched for; the simulator's fruit
hold the volume the truth states."""

from __future__ import annotations

import math

import numpy as np

from agent.drivers.sim.greenhouse import fruit_sphere
from host.mapping import fruit


def _fit(x: float, radius: float, points: int) -> fruit.Fruit:
    return fruit.Fruit(np.array([x, 0.0, 0.5]), radius, points, 0.0015, 0.55, [120.0, 160.0, 150.0])


def test_a_second_seed_on_one_fruit_is_dropped_keeping_the_better_supported():
    kept = fruit._merge_duplicates([_fit(0.0, 0.026, 200), _fit(0.006, 0.027, 350)])
    assert len(kept) == 1 and kept[0].points == 350 and kept[0].trustworthy


def test_neighbours_whose_fits_interpenetrate_a_little_are_both_counted_but_flagged():
    # true neighbours touch (centres >= r1 + r2 apart); +-2 mm radius fits may overlap by a few mm
    a, b, c = _fit(0.0, 0.027, 300), _fit(0.049, 0.027, 250), _fit(0.2, 0.025, 280)
    kept = fruit._merge_duplicates([a, b, c])
    assert len(kept) == 3
    assert not a.trustworthy and not b.trustworthy and c.trustworthy
    assert "interpenetrates" in b.reasons[0]


def test_a_radius_held_at_a_bound_is_counted_but_not_vouched_for():
    f = _fit(0.0, fruit.RADIUS_BOUNDS_M[1], 300)
    assert fruit._judge(f, 0.031, fruit.FIT_LIMITS) is None
    assert not f.trustworthy and "bound" in f.reasons[0]
    g = _fit(0.0, 0.0265, 300)
    assert fruit._judge(g, 0.0265, fruit.FIT_LIMITS) is None and g.trustworthy


def test_the_simulated_fruit_hold_the_true_volume_and_a_round_surface():
    v, f = fruit_sphere((0.1, 0.2, 0.3), 0.025)
    a, b, c = (v[f[:, k]] - [0.1, 0.2, 0.3] for k in range(3))
    volume = float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum()) / 6.0
    assert abs(volume / (4 / 3 * math.pi * 0.025**3) - 1) < 1e-3
    mid = np.linalg.norm((a + b + c) / 3, axis=1)  # face centres: the deepest points of the facets
    assert np.all(np.abs(mid / 0.025 - 1) < 0.006)
