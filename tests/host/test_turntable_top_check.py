"""The tuber's top against the sparse points on its cap (host.turntable_checks.check_top_support)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from host.turntable import TurntableOptions
from host.turntable_checks import check_top_support


def _ellipsoid(semi_axes, n: int, seed: int, top_raise: float = 0.0) -> np.ndarray:
    """Points on an ellipsoid resting on z = 0; ``top_raise`` lifts the cap above 80 % of its height."""
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(n, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    points = directions * np.asarray(semi_axes) + [0.0, 0.0, semi_axes[2]]
    cap = points[:, 2] > 1.6 * semi_axes[2]
    points[cap, 2] += top_raise * (points[cap, 2] - 1.6 * semi_axes[2]) / (0.4 * semi_axes[2])
    return points


SEMI_AXES = (0.045, 0.031, 0.025)


def test_a_top_standing_above_its_cap_points_is_flagged():
    hull = SimpleNamespace(vertices=_ellipsoid(SEMI_AXES, 40000, 1, top_raise=0.002))
    skin = _ellipsoid(SEMI_AXES, 3000, 2)
    quality: list[str] = []
    figures = check_top_support(hull, skin, TurntableOptions(), quality)
    assert figures["gap_m"] > 0.0015 and figures["cap_points"] >= 10
    assert len(quality) == 1 and quality[0].startswith("top:")


def test_a_top_on_its_cap_points_passes():
    hull = SimpleNamespace(vertices=_ellipsoid(SEMI_AXES, 40000, 1))
    skin = _ellipsoid(SEMI_AXES, 3000, 2)
    quality: list[str] = []
    figures = check_top_support(hull, skin, TurntableOptions(), quality)
    assert abs(figures["gap_m"]) < 0.0005 and quality == []


def test_too_few_cap_points_give_no_verdict():
    hull = SimpleNamespace(vertices=_ellipsoid(SEMI_AXES, 40000, 1, top_raise=0.002))
    skin = _ellipsoid(SEMI_AXES, 3000, 2)
    skin = skin[skin[:, 2] < 1.5 * SEMI_AXES[2]]  # no feature on the cap
    quality: list[str] = []
    assert check_top_support(hull, skin, TurntableOptions(), quality) == {"cap_points": 0}
    assert quality == []
