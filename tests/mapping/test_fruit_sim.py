"""The simulated row's fruit are solid: no fruit enters another, of its truss or of another truss of its
plant (trusses at nearby heights used to interpenetrate, 39 pairs on seed 1: a count no method can get)."""

from __future__ import annotations

import numpy as np

from agent.drivers.sim.greenhouse import make_plant


def test_no_two_fruit_of_a_plant_interpenetrate():
    rng = np.random.default_rng(18)
    colours = {"leaf": (0.2, 0.4, 0.1), "stem": (0.3, 0.5, 0.2)}
    pairs = 0
    for k in range(60):  # ~500 fruit, ~2000 pairs on one plant
        fruits = make_plant(rng, k, (0.0, 0.0), 0, colours).fruits
        c = np.array([f["centre_m"] for f in fruits])
        r = np.array([f["radius_m"] for f in fruits])
        gap = np.linalg.norm(c[:, None] - c[None], axis=2) - (r[:, None] + r[None])
        np.fill_diagonal(gap, np.inf)
        assert gap.min() > 0.0025, (k, gap.min())
        pairs += len(fruits) * (len(fruits) - 1) // 2
    assert pairs > 1500  # and the rule still leaves each plant its fruit (~8 a plant)
