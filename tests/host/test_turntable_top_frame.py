"""The posed plant's top near the frame's edge (host.turntable_width._reach_px, _check_cut_views): the
search beyond the hull's top is clipped to the frame, and a top whose silhouette runs out of the frame
is refused as unmeasured. Seed 3216: its top 16-23 px under the frame's top edge, every view's search
window crossed the edge and the top, good (-0.88 mm), was flagged as measured by no view.

The plant is a stem and one steep pointed leaf whose tip is its top (within 10 px of the same image
row in every view); the frame is moved down over it by shifting the camera's principal point."""

from __future__ import annotations

import numpy as np
import pytest

from host.dense import visual_hull
from tests.host.test_turntable_width import CAMERA, VOXEL, _leaf, ring_poses

LEAF = _leaf(110, 75, 25, 0.03, 0.012)
TRUE_TOP = float(LEAF[0][:, 2].max())


def _plant(shift_px: float):
    import tests.host.test_turntable_width as drawn

    camera = CAMERA.copy()
    camera[1, 2] -= shift_px  # the image moves up: its top edge comes down over the plant
    poses = ring_poses()
    original, drawn.CAMERA = drawn.CAMERA, camera  # the masks are drawn through the test's camera
    try:
        masks = drawn._masks(poses, [LEAF])
    finally:
        drawn.CAMERA = original
    bounds = (np.array([-0.04, -0.04, 0.08]), np.array([0.04, 0.04, 0.17]))
    hull = visual_hull(masks, poses, camera, bounds, VOXEL, inflate=VOXEL, tolerated_misses=2)
    return hull, masks, poses, camera


def _top(shift_px: float):
    from host.turntable import TurntableOptions
    from host.turntable_top import plant_top

    hull, masks, poses, camera = _plant(shift_px)
    strict = float(hull.vertices[:, 2].max()) - VOXEL
    traits = {"height_above_turntable_m": strict, "height_above_rim_m": strict - 0.1}
    quality: list[str] = []
    found = plant_top(hull, masks, poses, camera, TurntableOptions(), traits, quality)
    return traits["height_above_turntable_m"], found["top"], quality


def test_a_top_near_the_frame_edge_is_placed_by_windows_clipped_to_the_frame():
    # the tip 10-20 px under the frame's top edge: every view's 22 px search crosses it
    height, top, quality = _top(80.0)
    placed = top["placed"]
    assert placed["supported"] and placed["views"] >= 20 and placed["cut_views"] == 0, placed
    assert abs(height - TRUE_TOP) < 0.0005, height - TRUE_TOP  # +0.10 mm (the hull alone: -0.99)
    assert not quality, quality


def test_a_top_the_frame_cuts_in_some_views_is_placed_by_the_others():
    # the tip 5 px above to 5 px under the frame's top edge: cut in 11 views, whole in the others
    height, top, quality = _top(95.0)
    placed = top["placed"]
    assert placed["cut_views"] >= 5 and placed["cut_past_views"] == 0, placed
    assert placed["supported"] and placed["apex_views"] >= 3, placed
    assert abs(height - TRUE_TOP) < 0.0005, height - TRUE_TOP  # -0.24 mm (the hull alone: -8.8)
    assert not quality, quality


@pytest.mark.parametrize("shift_px", [105.0])
def test_a_top_the_frame_cuts_in_every_view_is_flagged(shift_px):
    # the tip 5-15 px above the frame's top edge: the hull and its top stop at the frame (-15 mm)
    height, top, quality = _top(shift_px)
    assert height < TRUE_TOP - 0.003
    assert top["placed"]["cut_past_views"] > 2 and not top["placed"]["supported"], top["placed"]
    assert top["doubt_mm"] is None
    assert any(line.startswith("height:") and "cut by the frame's edge" in line for line in quality), quality
