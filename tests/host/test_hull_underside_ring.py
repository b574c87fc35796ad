"""A held closure meets the seen skin round the unseen cap (host.hull_underside_evidence.
meet_seen_skin): an ellipsoid that stands above the skin there would carve what the views see (held
tuning seeds 3402 / 3436 / 3271 / 3263: 0.2-0.8 mm), so its misfit on the ring is carried in under the
cap and the doubt takes the move on."""

from __future__ import annotations

import numpy as np
import pytest

from host.hull_underside import close_unseen_underside
from host.hull_underside_evidence import meet_seen_skin
from tests.host.test_hull_underside import _hull


def _bowl(size: int = 41, spacing: float = 0.001):
    """(skin heights: a bowl, the cone's heights under it, unseen columns: the disc in the middle)."""
    i, j = np.indices((size, size)) - size // 2
    radius = np.hypot(i, j) * spacing
    skin = 0.020 + 2.0 * radius**2
    unseen = radius < 0.012
    # the cone hangs below the skin, tangent to it at the contact (seeds: 0.05 mm on the seen skin)
    cone = np.where(unseen, skin - 20.0 * (0.012 - radius) ** 2, skin)
    return skin, cone, unseen


def test_a_closure_above_the_skin_round_the_cap_is_moved_to_meet_it():
    skin, cone, unseen = _bowl()
    high = np.where(unseen, skin + 0.0005, np.nan)  # the fitted ellipsoid stands 0.5 mm high
    met, shift = meet_seen_skin(high, cone, unseen)
    assert shift == pytest.approx(0.0005, abs=0.1e-3)
    assert np.nanmax(np.abs(met - skin)[unseen]) < 0.15e-3  # it continues the skin under the cap
    assert np.isnan(met[0, 0])  # the seen columns are the hull's own


def test_a_closure_on_the_skin_or_without_a_ring_is_left_alone():
    skin, cone, unseen = _bowl()
    exact = np.where(unseen, skin, np.nan)
    met, shift = meet_seen_skin(exact, cone, unseen)
    assert abs(shift) < 0.1e-3 and np.nanmax(np.abs(met - exact)[unseen]) < 0.1e-3
    everything = np.ones_like(unseen)  # no seen column: no ring to meet
    met, shift = meet_seen_skin(exact, np.where(everything, cone, np.nan), everything)
    assert shift == 0.0 and np.array_equal(met, exact, equal_nan=True)


def test_an_exact_held_ellipsoid_barely_moves_and_the_doubt_takes_the_move_on():
    hull, poses = _hull(25.0, lift_m=0.025)
    closed, report = close_unseen_underside(hull, poses, floor_z=0.0)
    assert report.closed and abs(report.ring_shift_m) < 0.3e-3
    assert report.doubt_m >= abs(report.ring_shift_m)
    assert closed.vertices[:, 2].min() == pytest.approx(0.025, abs=0.4e-3)
    assert "ring_shift_m" in report.summary()
