"""host.tuber_mask_cuts: a shaded side cut out of a view's mask along a convex stretch of its outline,
moved back out to the image's edge inside the other views' hull, on a sphere resting on the table
seen by a ring of cameras (the fixture of test_tuber_bites)."""

from __future__ import annotations

import numpy as np
import pytest

from host.tuber_bites import fill_bites
from host.tuber_mask_cuts import mend_convex_cuts, moved_to_edge
from tests.host.test_tuber_bites import MATRIX, SHAPE, _scene_masks, _surface_points, sphere_views

TABLE, SKIN, SHADE = 100, 200, 30  # the shaded side is darker than the table, with an edge against it


@pytest.fixture(scope="module")
def sphere():
    return sphere_views()


def _cut(mask: np.ndarray, depth_px: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """(the mask with its lowest ``depth_px`` rows taken off: a straight cut, so the mask stays
    convex; the pixels cut)."""
    rows = np.nonzero(mask.any(axis=1))[0]
    cut = mask.copy()
    cut[rows.max() - depth_px + 1 :] = False
    return cut, mask & ~cut


def _images(masks: dict, shaded: dict) -> dict:
    images = {}
    for name, mask in masks.items():
        image = np.full((*SHAPE, 3), TABLE, np.uint8)
        image[mask] = SKIN
        image[shaded.get(name, np.zeros(SHAPE, bool))] = SHADE
        images[name] = image
    return images


def test_a_convex_cut_in_neighbouring_views_is_moved_out_to_the_edge(sphere):
    poses, masks = sphere
    cut_masks, shaded = dict(masks), {}
    for name in ("v03", "v04", "v05"):
        cut_masks[name], shaded[name] = _cut(masks[name])
    lost = {n: int(shaded[n].sum()) for n in shaded}
    assert min(lost.values()) > 300
    # the bite fill, bounded by the mask's convex outline, cannot mend a straight cut
    filled, _ = fill_bites(cut_masks, poses, MATRIX, _surface_points(), _scene_masks(masks), voxel_m=0.002)
    assert all((masks[n] & ~filled[n]).sum() > 0.8 * lost[n] for n in shaded)
    mended = dict(cut_masks)
    summary = mend_convex_cuts(
        _images(masks, shaded), mended, _scene_masks(masks), poses, MATRIX, _surface_points(), voxel_m=0.002
    )
    for name in shaded:
        assert (masks[name] & ~mended[name]).sum() < 0.25 * lost[name]
        assert (mended[name] & ~masks[name]).sum() < 0.1 * lost[name]
    assert summary["added_px"] > 0.75 * sum(lost.values())
    assert set(summary["changed"]) <= set(shaded)


def test_masks_on_their_edges_gain_nothing(sphere):
    poses, masks = sphere
    mended = dict(masks)
    summary = mend_convex_cuts(
        _images(masks, {}), mended, _scene_masks(masks), poses, MATRIX, _surface_points(), voxel_m=0.002
    )
    assert summary["added_px"] == 0


def test_the_hull_under_the_belly_on_flat_table_is_not_taken():
    # a disc on flat table; the bound reaches 15 px under it (the lip no view carves), no edge there
    yy, xx = np.mgrid[: SHAPE[0], : SHAPE[1]]
    mask = (yy - 240) ** 2 + (xx - 320) ** 2 <= 60**2
    image = np.full((*SHAPE, 3), TABLE, np.uint8)
    image[mask] = SKIN
    bound = ((yy - 240) ** 2 + (xx - 320) ** 2 <= 62**2) | ((abs(xx - 320) < 40) & (yy < 315))
    out, added = moved_to_edge(image, mask, bound)
    assert added < 40 and (out & ~bound).sum() == 0


def test_bad_inputs_are_refused_with_one_line(sphere):
    poses, masks = sphere
    points = _surface_points()
    points[0, 0] = np.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        mend_convex_cuts(_images(masks, {}), dict(masks), _scene_masks(masks), poses, MATRIX, points)
    with pytest.raises(ValueError, match="camera matrix"):
        mend_convex_cuts(
            _images(masks, {}), dict(masks), _scene_masks(masks), poses, np.eye(2), _surface_points()
        )


def test_few_views_leave_the_masks_alone(sphere):
    poses, masks = sphere
    few = {n: masks[n] for n in list(masks)[:4]}
    summary = mend_convex_cuts(
        _images(few, {}), dict(few), _scene_masks(few), poses, MATRIX, _surface_points()
    )
    assert summary["added_px"] == 0 and summary["changed"] == []
