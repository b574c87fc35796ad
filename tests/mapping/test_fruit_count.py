"""The fruit count's rules on fitted spheres: a fit wedged into the gap between two counted fruit is not
counted; truss neighbours that touch are both counted."""

from __future__ import annotations

import numpy as np

from host.mapping import fruit


def _fit(x: float, z: float, radius: float, points: int) -> fruit.Fruit:
    return fruit.Fruit(np.array([x, 0.0, z]), radius, points, 0.0015, 0.55, [120.0, 160.0, 150.0])


def test_a_fit_wedged_between_two_counted_fruit_is_dropped():
    left, right = _fit(0.0, 0.5, 0.026, 300), _fit(0.054, 0.5, 0.026, 280)  # touching truss neighbours
    wedge = _fit(0.027, 0.47, 0.028, 150)  # across their facing caps, entering both
    kept = fruit._merge_duplicates([left, wedge, right])
    assert kept == [left, right] and left.trustworthy and right.trustworthy


def test_a_chain_of_touching_fruit_is_all_counted():
    chain = [_fit(0.053 * k, 0.5, 0.026, 300 - k) for k in range(4)]  # each touches the next, 1 mm apart
    assert len(fruit._merge_duplicates(chain)) == 4
