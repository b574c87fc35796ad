"""host.sfm with known camera poses (a posed turntable run): the sparse model is triangulated with the
cameras held at their poses, never freely mapped; and the views' contrast is stretched before SIFT."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from agent.errors import ReconstructionError
from host.sfm import Intrinsics, SfmOptions, load_middlebury_cameras, run_sfm
from host.sfm.colmap import _extract, _match, stretch_contrast
from host.sfm.known_poses import epipolar_agreement

KNOWN = SfmOptions(triangulate_known_poses=True, matching="ring", ring_neighbours=2)


@pytest.fixture(scope="module")
def temple(shared_data):
    folder = shared_data / "middlebury_multiview" / "templeSparseRing"
    calibrations, truth = load_middlebury_cameras(folder / "templeSR_par.txt")
    names = sorted(truth)[:8]  # eight neighbouring views of the ring: a few seconds of SIFT
    k = calibrations[names[0]]
    return folder, names, Intrinsics(k[0, 0], k[1, 1], k[0, 2], k[1, 2], 640, 480), truth


def test_a_dim_view_is_stretched_to_the_full_range_inside_its_mask():
    rng = np.random.default_rng(3)
    dim = np.full((60, 80, 3), 20, np.uint8)
    dim[10:50, 20:60] = rng.integers(30, 70, size=(40, 40, 3), dtype=np.uint8)  # dark textured object
    mask = np.zeros((60, 80), bool)
    mask[10:50, 20:60] = True
    grey = stretch_contrast(dim, mask)
    assert grey.ndim == 2 and grey.dtype == np.uint8
    inside = grey[mask]
    assert np.percentile(inside, 99) >= 250 and np.percentile(inside, 1) <= 5
    assert grey[0, 0] == 0  # the background below the object's range is clipped, not stretched with it
    # a view already spanning the range is hardly changed, and a flat one is not blown up into noise
    bright = np.repeat(rng.integers(0, 256, size=(60, 80, 1), dtype=np.uint8), 3, axis=2)
    change = stretch_contrast(bright, None).astype(int) - cv2.cvtColor(bright, cv2.COLOR_BGR2GRAY)
    assert np.abs(change).max() <= 4
    flat = np.full((60, 80, 3), 100, np.uint8)
    flat[0, 0] = 103
    assert int(stretch_contrast(flat, None).max()) <= 3 * 255 // 8 + 1


def test_known_poses_are_triangulated_with_the_cameras_held(temple, monkeypatch):
    folder, names, intrinsics, truth = temple

    def no_free_mapping(*args, **kwargs):
        raise AssertionError("free incremental mapping ran although every pose is known")

    monkeypatch.setattr("host.sfm.pipeline._map", no_free_mapping)
    result = run_sfm(folder, names, intrinsics, prior_poses={n: truth[n] for n in names}, options=KNOWN)
    assert sorted(result.registered_names) == names
    for name in names:  # the cameras stay where the rig says they are
        assert np.allclose(result.cam_from_world[name], truth[name], atol=1e-6)
    assert len(result.points) >= 200
    assert result.mean_reprojection_px < 1.0
    # the points sit on the temple (about 0.1 m across around the origin of its frame), not scattered
    centre = np.median(result.points, axis=0)
    assert np.percentile(np.linalg.norm(result.points - centre, axis=1), 90) < 0.15


def test_the_matches_tell_right_poses_from_mixed_up_ones_on_their_epipolar_lines(temple, tmp_path):
    folder, names, intrinsics, truth = temple
    database = tmp_path / "database.db"
    _extract(database, folder, names, intrinsics, None, KNOWN)
    _match(database, names, tmp_path, KNOWN)
    right, checked = epipolar_agreement(database, {n: truth[n] for n in names})
    order = [names[i] for i in (3, 6, 0, 5, 1, 7, 2, 4)]  # the rig's angles mixed up
    mixed, _ = epipolar_agreement(database, dict(zip(names, [truth[n] for n in order], strict=True)))
    assert checked > 500
    assert right > 0.95 and mixed < 0.6  # measured 0.99 and 0.29


def test_known_poses_with_too_few_points_are_refused(temple, tmp_path):
    folder, names, intrinsics, truth = temple
    # masks that leave each view a 40 px square: a handful of features, no model to trust
    masks = {n: np.zeros((480, 640), np.uint8) for n in names}
    for mask in masks.values():
        mask[220:260, 300:340] = 1
    options = SfmOptions(
        triangulate_known_poses=True, matching="ring", ring_neighbours=2, min_features_per_image=0
    )
    with pytest.raises(
        ReconstructionError, match=r"sfm/mapping: only \d+ points triangulated with the known"
    ):
        run_sfm(
            folder, names, intrinsics, masks=masks, prior_poses={n: truth[n] for n in names}, options=options
        )
