"""A pose-less sweep gives the same model twice: COLMAP's triangulation is seeded (its default seeds
from the clock) and pose-less sweeps run it on one thread (two threads gave other tracks and scales
0.015 % apart on varied seed 3014; bench/poseless_determinism.py prints such runs side by side)."""

from __future__ import annotations

import cv2  # noqa: F401  (before pycolmap, see host.sfm)
import numpy as np
import pytest

from host.sfm import SfmOptions, run_sfm
from host.turntable import load_turntable_views, write_simulated_run


def _sweep(run, options):
    views = load_turntable_views(run)
    return run_sfm(
        run,
        [v.name for v in views],
        views[0].intrinsics,
        options=options,
        turntable_angles_deg={v.name: v.angle_deg for v in views},
    )


@pytest.mark.slow
def test_two_runs_of_a_poseless_sweep_give_identical_figures(tmp_path):
    run = write_simulated_run(
        tmp_path, "potted_plant", seed=0, views=24, image_scale=0.5, camera_pose=False, run_id="twice"
    )
    options = SfmOptions(matching="ring", ring_neighbours=3, pre_blur_sigma_px=1.0)
    first, second = _sweep(run, options), _sweep(run, options)
    assert first.turntable_rig is not None and len(first.points) >= 50
    assert sorted(first.cam_from_world) == sorted(second.cam_from_world)
    np.testing.assert_array_equal(first.points, second.points)
    np.testing.assert_array_equal(
        first.turntable_rig.cam_from_table_at_zero, second.turntable_rig.cam_from_table_at_zero
    )
    for name, pose in first.cam_from_world.items():
        np.testing.assert_array_equal(pose, second.cam_from_world[name])
