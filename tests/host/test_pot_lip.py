"""A pot whose hull widens into a lip just under the rim before the cone over its opening (posed
seed 3094) has a clear rim; leaves lying on the rim, wider than the lip, still leave it unclear
(host.pot._narrowing_past_lip)."""

from __future__ import annotations

import numpy as np
import pytest

from host.pot import find_pot
from tests.host.test_pot import _hull, _pot_field

RIM = 0.1


def _lipped(x, y, z, lip=0.06, cover=None):
    """The frustum pot of tests/host/test_pot.py whose top 6 mm flare out by ``lip`` of the radius,
    with a disc of radius ``cover`` lying on the rim when given."""
    rho = np.hypot(x, y)
    radius = 0.045 + 0.015 * np.clip(z, 0, RIM) / RIM
    flare = 1 + lip * np.clip((z - (RIM - 0.006)) / 0.006, 0, 1)
    wall = np.minimum(radius * flare - rho, np.minimum(z, RIM - z))
    field = np.maximum(wall, _pot_field(x, y, z, rim=RIM))
    if cover is not None:
        field = np.maximum(field, np.minimum(cover - rho, np.minimum(z - RIM, RIM + 0.012 - z)))
    return field


def test_a_lip_under_the_rim_is_a_clear_rim():
    pot = find_pot(_hull(_lipped))
    assert pot.confident, pot.problems
    assert pot.rim_narrowing > 1.0
    assert pot.rim_z == pytest.approx(RIM, abs=0.004)


def test_leaves_on_a_lipped_rim_still_leave_it_unclear():
    pot = find_pot(_hull(lambda x, y, z: _lipped(x, y, z, cover=0.075)))
    assert not pot.confident and any("no clear rim" in p for p in pot.problems)
