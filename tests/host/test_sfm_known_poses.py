"""host.sfm with known camera poses (a posed turntable run): the sparse model is triangulated with the
cameras held at their poses, never freely mapped; and the views' contrast is stretched before SIFT."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from agent.errors import ReconstructionError
from host.sfm import Intrinsics, SfmOptions, load_middlebury_cameras, run_sfm
from host.sfm.colmap import stretch_contrast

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


def test_known_poses_that_the_matches_contradict_are_refused(temple):
    folder, names, intrinsics, truth = temple
    wrong = Intrinsics(intrinsics.fx * 0.7, intrinsics.fy * 0.7, intrinsics.cx, intrinsics.cy, 640, 480)
    with pytest.raises(ReconstructionError, match=r"sfm/(mapping|alignment): .*known camera poses"):
        run_sfm(folder, names, wrong, prior_poses={n: truth[n] for n in names}, options=KNOWN)
