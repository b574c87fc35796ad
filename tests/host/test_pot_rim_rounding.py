"""The rim where the wall's line meets the cone over the opening, read on the cone's straight part.

Near the rim every view bounds the cone over the opening almost alike, and the hull is the least of
their pixel-quantised outlines: with the simulator's true masks and poses (seed 3172, 0.67 mm pixels)
the hull's cone lies 0.46 mm inside the true one at the rim, 0.29 mm 2 mm above it, 0.17 mm at 4 mm
and 0.01 mm at 6 mm (at twice the resolution, half of it). Read on the two slices just above the
wall, the rim came 0.21 mm low (posed plants: +0.2 to +0.5 mm on the height above the rim)."""

from __future__ import annotations

import numpy as np
import pytest

from host.pot import find_pot
from tests.host.test_pot import _hull


def _rounded_pot(x, y, z, rim, cone_slope, rounding=0.00046, band=0.006):
    """A frustum pot on the table whose cone over the opening is pulled in by ``rounding`` at the rim,
    less linearly up to ``band`` above it (as the true masks' hull is)."""
    rho = np.hypot(x, y)
    r1 = 0.06
    wall = 0.045 + (r1 - 0.045) * np.clip(z, 0, rim) / rim - rho
    pot = np.minimum(wall, np.minimum(z, rim - z))
    pulled = rounding * np.clip(1 - (z - rim) / band, 0, 1)
    cone = np.minimum(r1 - cone_slope * (z - rim) - pulled - rho, z - rim)
    return np.maximum(pot, cone)


@pytest.mark.parametrize("rim", [0.0913, 0.1, 0.1127])
@pytest.mark.parametrize("cone_slope", [2.2, 1.3])
def test_the_rim_is_not_pulled_down_by_the_cones_rounding(rim, cone_slope):
    pot = find_pot(_hull(lambda x, y, z: _rounded_pot(x, y, z, rim, cone_slope), high=(0.08, 0.08, 0.14)))
    assert pot.confident, pot.problems
    assert pot.rim_z == pytest.approx(rim, abs=0.0001), (pot.rim_z - rim) * 1e3
