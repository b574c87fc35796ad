"""Issue 18f: a plant's top is its narrow growing tip, not the support string above it."""

from __future__ import annotations

import numpy as np

from host.mapping.plants import plant_top


def _plant_with_tip_and_string(rng: np.random.Generator) -> np.ndarray:
    body = rng.uniform([-0.2, -0.2, 0.05], [0.2, 0.2, 0.6], (6000, 3))
    # the growing tip: a small leaf 14 x 20 mm, its highest point 0.645 m, a few dozen points in the map
    tip = rng.uniform([-0.007, -0.01, 0.625], [0.007, 0.01, 0.645], (30, 3))
    # the string from the tip up: one voxel's line and its noise (a map rarely shows it at all)
    z = np.linspace(0.66, 1.6, 200)
    string = np.column_stack([rng.normal(0, 0.002, 200), rng.normal(0, 0.002, 200), z])
    return np.concatenate([body, tip, string])


def test_a_narrow_tip_is_the_top_and_the_string_above_is_not():
    top = plant_top(_plant_with_tip_and_string(np.random.default_rng(3)))
    assert abs(top - 0.645) < 0.002, top


def test_one_point_above_the_plant_does_not_raise_it():
    rng = np.random.default_rng(4)
    p = np.concatenate([rng.uniform([-0.2, -0.2, 0.05], [0.2, 0.2, 0.6], (3000, 3)), [[0.0, 0.0, 0.9]]])
    assert abs(plant_top(p) - 0.6) < 0.005
