"""The pot found by its wall in a visual hull (host.pot), on hulls whose faults are those seen on the
varied scenes: a wedge the masks failed to carve, a flat cut where a mask missed the pot, a leaf
hanging over the side, an off-centre pot, rims between the grid's slices; and the refusals and flags:
no pot, a barrel, a rim hidden under leaves, a square pot."""

from __future__ import annotations

import numpy as np
import pytest

from agent.errors import ReconstructionError
from host.dense import HullGrid, HullMesh, marching_tetrahedra
from host.pot import find_pot, pot_surface, slice_circles

SPACING = 0.002


def _hull(field_fn, low=(-0.08, -0.08, -0.004), high=(0.08, 0.08, 0.15), spacing=SPACING) -> HullMesh:
    """A hull whose field is ``field_fn(x, y, z)`` (metres, > 0 inside), as host.dense makes them."""
    axes = [np.arange(lo, hi + spacing, spacing) for lo, hi in zip(low, high, strict=True)]
    x, y, z = np.meshgrid(*axes, indexing="ij")
    field = np.asarray(field_fn(x, y, z), np.float64)
    vertices, faces = marching_tetrahedra(field, np.array(low), spacing)
    return HullMesh(vertices, faces, None, HullGrid(np.array(low), spacing, field.astype(np.float32)))


def _pot_field(x, y, z, rim=0.0913, r0=0.045, r1=0.06, centre=(0.0, 0.0), cone_slope=2.0):
    """Signed distance (roughly) to a frustum pot on the table with the uncarved cone over its opening:
    ``cone_slope`` is how fast the cone narrows per metre of height (a camera ~27 deg above)."""
    rho = np.hypot(x - centre[0], y - centre[1])
    wall = r0 + (r1 - r0) * np.clip(z, 0, rim) / rim - rho
    pot = np.minimum(wall, np.minimum(z, rim - z))
    cone = np.minimum(r1 - cone_slope * (z - rim) - rho, z - rim)
    return np.maximum(pot, cone)


def _leaf_field(x, y, z, height=0.135):
    """A flat leaf well above the rim, wider than the pot."""
    return np.minimum(0.003 - np.abs(z - height), np.minimum(0.015 - np.abs(y), 0.075 - np.abs(x)))


def test_a_frustum_pot_off_centre_gives_its_rim_between_slices():
    centre = (0.012, -0.007)
    hull = _hull(lambda x, y, z: np.maximum(_pot_field(x, y, z, centre=centre), _leaf_field(x, y, z)))
    pot = find_pot(hull)
    assert pot.confident, pot.problems
    assert pot.rim_z == pytest.approx(0.0913, abs=0.0008)  # the slices are 2 mm apart
    assert pot.top_diameter == pytest.approx(0.12, abs=0.0015)
    assert pot.centre_xy == pytest.approx(centre, abs=0.001)
    assert pot.confidence > 0.95 and pot.line_rms_rel < 0.005 and pot.rim_narrowing > 1.5
    assert pot.foot_z == pytest.approx(0.0, abs=SPACING)
    assert pot_surface(hull, pot)[:, 2].max() <= pot.rim_z + 1e-9


@pytest.mark.parametrize("rim", [0.0781, 0.1, 0.1127])
def test_the_rim_height_holds_wherever_it_falls_between_slices(rim):
    pot = find_pot(_hull(lambda x, y, z: _pot_field(x, y, z, rim=rim, cone_slope=1.3)))
    assert pot.rim_z == pytest.approx(rim, abs=0.0008)
    assert pot.confident, pot.problems


def test_a_wedge_the_masks_left_and_a_flat_cut_do_not_lose_the_pot():
    # the two faults behind the rims lost on the varied scenes (seeds 3004 and 3013 of the plant
    # bench): the old area/farthest-node roundness fell below its bound on every slice they touched
    def faulty(x, y, z):
        field = _pot_field(x, y, z, rim=0.0957)
        low = (z > 0.006) & (z < 0.07)
        wedge = 0.062 - np.abs(x) * 3.0 - y  # a spike towards +y, 12 mm beyond the wall
        field = np.where(low & (y > 0), np.maximum(field, np.minimum(wedge, 0.062 - y)), field)
        # a chord: the mask missed the pot's -x side beyond 40 mm from the axis
        return np.where(z < 0.045, np.minimum(field, x + 0.04), field)

    pot = find_pot(_hull(faulty))
    assert pot.rim_z == pytest.approx(0.0957, abs=0.0008)
    assert pot.top_diameter == pytest.approx(0.12, abs=0.002)
    assert pot.confident, pot.problems
    assert pot.confidence < 0.95  # the faulty directions are not counted as wall


def test_a_leaf_hanging_over_the_side_is_left_out_of_the_wall():
    def hanging(x, y, z):
        leaf = np.minimum(0.002 - np.abs(x - 0.07), np.minimum(0.012 - np.abs(y), 0.01 - np.abs(z - 0.06)))
        return np.maximum(_pot_field(x, y, z), leaf)

    pot = find_pot(_hull(hanging))
    assert pot.rim_z == pytest.approx(0.0913, abs=0.0008)
    assert pot.top_diameter == pytest.approx(0.12, abs=0.0015)


def test_no_pot_is_refused_and_shapes_that_are_no_frustum_pot_are_flagged():
    with pytest.raises(ReconstructionError, match="pot"):  # a tuft of leaves standing on the table
        find_pot(_hull(lambda x, y, z: np.minimum(0.004 - np.abs(y), np.minimum(z, 0.1 - z))))
    barrel = _hull(
        lambda x, y, z: np.minimum(
            0.03 + 0.9 * z * (0.09 - z) / 0.09 - np.hypot(x, y), np.minimum(z, 0.09 - z)
        )
    )
    _refused_or_flagged(barrel)
    # leaves lying on the rim: the hull does not narrow over it, the rim cannot be placed
    covered = find_pot(
        _hull(
            lambda x, y, z: np.maximum(
                _pot_field(x, y, z), np.minimum(0.075 - np.hypot(x, y), np.minimum(z - 0.0913, 0.11 - z))
            )
        )
    )
    assert not covered.confident and any("rim" in p for p in covered.problems)


def _refused_or_flagged(hull: HullMesh) -> None:
    try:
        pot = find_pot(hull)
    except ReconstructionError as error:
        assert "pot" in str(error)
        return
    assert not pot.confident


def test_a_square_pot_is_not_taken_for_a_round_one():
    _refused_or_flagged(
        _hull(lambda x, y, z: np.minimum(0.05 - np.maximum(np.abs(x), np.abs(y)), np.minimum(z, 0.09 - z)))
    )


def test_slice_circles_measure_radius_by_the_wall():
    rows = slice_circles(_hull(lambda x, y, z: _pot_field(x, y, z, r0=0.05, r1=0.05)))
    wall = [r for r in rows if r is not None and 0.004 < r.z < 0.085]
    assert all(r.radius == pytest.approx(0.05, abs=0.0004) and r.support > 0.95 for r in wall)


def test_a_flange_at_the_foot_is_no_start_of_the_wall():
    # the pot's shadow on the table stays in learnt masks and widens the hull's lowest slices
    def flanged(x, y, z):
        flange = np.minimum(0.065 - np.hypot(x, y), np.minimum(z, 0.003 - z))
        return np.maximum(_pot_field(x, y, z), flange)

    pot = find_pot(_hull(flanged))
    assert pot.rim_z == pytest.approx(0.0913, abs=0.0008)
    assert pot.foot_z < 0.008 and pot.confident, pot.problems
