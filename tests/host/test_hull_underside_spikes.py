"""What hangs under a held object's closed bottom narrower than a ball (host.hull_underside_spikes): the
pin's stub and the cone's ridges set the thickness by themselves (held tuning seeds 3260, 3280, 3426:
thickness +4.5, +4.7, +3.5 mm, the stub or a ridge 3-4 mm below the closure)."""

from __future__ import annotations

import numpy as np
import pytest

from host.dense import HullGrid, HullMesh
from host.hull_underside import close_unseen_underside
from host.hull_underside_spikes import spike_lift
from host.mesh import marching_cubes
from tests.host.test_hull_underside import _hull

SPACING = 0.001


def _bowl(size: int = 41) -> np.ndarray:
    """A held tuber's bottom as a height field: a paraboloid of 25 mm radius of curvature, NaN outside."""
    x = (np.arange(size) - size // 2) * SPACING
    gx, gy = np.meshgrid(x, x, indexing="ij")
    height = 0.02 + (gx**2 + gy**2) / (2 * 0.025)
    return np.where(np.hypot(gx, gy) < 0.018, height, np.nan)


def test_a_stub_is_lifted_to_the_skin_and_a_smooth_bottom_is_left_alone():
    bottom = _bowl()
    assert not spike_lift(bottom, SPACING).any()  # the ball rolls under a smooth bottom everywhere
    stubbed = bottom.copy()
    stubbed[22:25, 18:21] -= 0.004  # a 3 mm stub 4 mm deep beside the lowest point
    lift = spike_lift(stubbed, SPACING)
    # lifted to where the ball reaches: it enters a stub narrower than itself by a millimetre or so
    assert (lift[22:25, 18:21] > 0.002).all() and lift.max() <= 0.004 + 1e-9
    outside = np.ones(lift.shape, bool)
    outside[22:25, 18:21] = False
    assert not lift[outside].any()


def test_a_ridge_under_half_a_millimetre_stays():
    bottom = _bowl()
    bottom[20, 10:30] -= 0.0004  # a shallow edge of the cone: flesh the masks may already have cut
    assert not spike_lift(bottom, SPACING).any()


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -0.001, 0.0, "1", None])
def test_the_door_refuses_a_bad_spacing(bad):
    with pytest.raises(ValueError, match="spike_lift"):
        spike_lift(_bowl(), bad)


def test_a_held_ellipsoid_with_a_pin_stub_closes_as_without_it():
    """Exact silhouettes of a held ellipsoid (its true bottom at 25 mm) with a 3 mm stub 4 mm deep
    under its belly, where the pin meets it: the old closure kept the stub (lowest point 17 to 20 mm,
    a thickness 4-8 mm over), and its steep sides are no unseen columns."""
    hull, poses = _hull(25.0, 0.025)
    plain = close_unseen_underside(hull, poses, floor_z=0.0)[0].vertices[:, 2].min()
    grid = hull.grid
    axes = [grid.origin[k] + SPACING * np.arange(grid.field.shape[k]) for k in range(3)]
    x, y, z = np.meshgrid(*axes, indexing="ij")
    centre = hull.vertices.mean(axis=0)
    for dx in (0.01,):  # off the lowest point, where the closure's unseen columns end
        column = grid.field[np.argmin(abs(axes[0] - centre[0] - dx)), np.argmin(abs(axes[1] - centre[1]))]
        lowest = axes[2][np.argmax(column > 0)]
        rod = np.minimum(0.0015 - np.hypot(x - centre[0] - dx, y - centre[1]), z - (lowest - 0.004))
        rod = np.minimum(rod, lowest + 0.004 - z)
        field = np.maximum(grid.field, rod.astype(grid.field.dtype))
        stubbed = HullMesh(
            *marching_cubes(field, grid.origin, SPACING), None, HullGrid(grid.origin, SPACING, field)
        )
        closed, report = close_unseen_underside(stubbed, poses, floor_z=0.0)
        assert report.closed and report.spike_lift_m > 0.002, report.summary()
        assert closed.vertices[:, 2].min() == pytest.approx(plain, abs=0.3e-3), dx
        assert report.summary()["spike_columns"] == report.spike_columns > 0
