"""The posed plant's top placed by the silhouettes (host.turntable_top, host.turntable_width.place_tip)
on the width tests' synthetic plant: point-sampled masks lose a pointed leaf's sub-pixel tip, and the
hull's top stands under the leaf's (the simulated plants' heights read 0.2-1.4 mm low)."""

from __future__ import annotations

import numpy as np
import pytest

from host.dense import visual_hull
from host.turntable_width import place_tip
from tests.host.test_turntable_width import CAMERA, LEAVES, VOXEL, _leaf, _masks, ring_poses

# the width tests' two lower leaves and a steep top leaf whose tip is the plant's top
TOP_LEAVES = [*LEAVES[:2], _leaf(110, 50, 25, 0.03, 0.012)]
TRUE_TOP = max(float(outline[:, 2].max()) for outline, _ in TOP_LEAVES)


@pytest.fixture(scope="module")
def plant():
    poses = ring_poses()
    masks = _masks(poses, TOP_LEAVES)
    bounds = (np.array([-0.08, -0.08, 0.0]), np.array([0.08, 0.08, 0.17]))
    hull = visual_hull(masks, poses, CAMERA, bounds, VOXEL, inflate=VOXEL, tolerated_misses=2)
    return hull, masks, poses


def _plant_top(plant, masks=None):
    from host.turntable import TurntableOptions
    from host.turntable_top import plant_top

    hull, own_masks, poses = plant
    strict = float(hull.vertices[:, 2].max()) - VOXEL
    traits = {"height_above_turntable_m": strict, "height_above_rim_m": strict - 0.1, "width_m": 0.1}
    quality: list[str] = []
    found = plant_top(hull, masks or own_masks, poses, CAMERA, TurntableOptions(), traits, quality)
    return strict, traits, quality, found


def test_a_pointed_top_the_hull_carved_is_placed_by_the_silhouettes(plant):
    strict, traits, quality, found = _plant_top(plant)
    assert strict < TRUE_TOP - 0.0008  # the hull alone: 1.07 mm low
    placed = found["top"]["placed"]
    assert placed["supported"] and placed["apex_views"] >= 3, placed
    assert abs(traits["height_above_turntable_m"] - TRUE_TOP) < 0.0005, traits  # +0.17 mm
    rise = traits["height_above_turntable_m"] - strict
    assert traits["height_above_rim_m"] == pytest.approx(strict - 0.1 + rise)
    assert found["top"]["placed_top_mm"] == pytest.approx(traits["height_above_turntable_m"] * 1e3, abs=0.01)
    # the masks against the placed top (not the hull's, 1.07 mm lower): no higher in most views (in
    # one, another leaf's carved tip outreaches it by 1.95 mm)
    checked = found["top_in_masks"]
    assert checked["median_rise_mm"] < 0.5 and checked["views_over_goal"] == 0, checked


def test_place_tip_refuses_what_is_no_point_or_direction(plant):
    hull, masks, poses = plant
    with pytest.raises(ValueError, match="3 finite numbers"):
        place_tip([0.0, np.nan, 0.1], [0, 0, 1], hull.vertices, hull.faces, masks, poses, CAMERA)
    with pytest.raises(ValueError, match="3 finite numbers"):
        place_tip([0.0, 0.1], [0, 0, 1], hull.vertices, hull.faces, masks, poses, CAMERA)
    with pytest.raises(ValueError, match="must not be zero"):
        place_tip([0.0, 0.0, 0.1], [0, 0, 0], hull.vertices, hull.faces, masks, poses, CAMERA)


def _tip(**fields):
    from host.turntable_width import TipReach

    return TipReach(np.zeros(3), np.array([0.0, 0.0, 1.0]), **fields)


@pytest.mark.parametrize(
    ("tip", "doubt_mm", "flagged"),
    [
        # placed (or agreeing with the hull): the apex's own doubt
        (_tip(supported=True, doubt_m=0.0005), 0.5, False),
        (_tip(supported=True, doubt_m=0.002), 2.0, True),
        # 5 views reach beyond the hull but pin no apex (a flat top): the third-furthest reach and the
        # half pixel
        (
            _tip(reaches_m=[0.0, 0.0005, 0.001, 0.002, 0.003], footprints_m=[0.0005] * 5, beyond=5),
            1.25,
            False,
        ),
        (_tip(reaches_m=[0.0, 0.001, 0.002, 0.003, 0.004], footprints_m=[0.0005] * 5, beyond=5), 2.25, True),
        # two views measure it: nothing checks the hull's top
        (
            _tip(reaches_m=[0.0, 0.0], footprints_m=[0.0005] * 2, unsupported="measured by 2 views"),
            None,
            True,
        ),
    ],
)
def test_the_height_carries_the_doubt_its_top_was_placed_with(tip, doubt_mm, flagged):
    from host.turntable_top import TopOptions, _placed_top_problems, top_doubt

    doubt = top_doubt(tip, tolerated_misses=2)
    assert (doubt is None) == (doubt_mm is None)
    if doubt_mm is not None:
        assert doubt * 1e3 == pytest.approx(doubt_mm)
    problems = _placed_top_problems(tip, doubt, 0.3, TopOptions())
    assert bool(problems) == flagged and all(line.startswith("height:") for line in problems), problems
