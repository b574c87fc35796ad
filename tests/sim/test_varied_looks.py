"""Varied turntable scenes (``varied=True``): a different look per seed, the same look for the same
seed, and ground truth that still holds (a tuber on a pin, a plant off centre)."""

from __future__ import annotations

import numpy as np
import pytest

from agent.drivers.sim.scene import PinholeCamera, default_camera_for, make_scene, varied_camera_for

SMALL = PinholeCamera.from_fov(160, 90, 125.0)


def test_varied_looks_differ_by_seed_and_repeat_for_the_same_seed():
    skins = {make_scene("tuber", seed=s, varied=True).primitive("tuber").material.rgb for s in range(8)}
    pots = {make_scene("potted_plant", seed=s, varied=True).primitive("pot").material.rgb for s in range(8)}
    assert len(skins) == 8 and len(pots) == 8
    cam, pose = varied_camera_for("tuber", 5)
    a = make_scene("tuber", seed=5, varied=True).render(SMALL, pose, 30.0, outputs=("color",)).color
    b = make_scene("tuber", seed=5, varied=True).render(SMALL, pose, 30.0, outputs=("color",)).color
    assert np.array_equal(a, b)
    # the default scene is untouched by the option's existence
    default = make_scene("tuber", seed=0)
    assert default.primitive("tuber").material.rgb == (0.80, 0.62, 0.34)
    assert default_camera_for("tuber")[1].tolist() != pose.tolist()


def test_a_pinned_tuber_floats_above_the_table_and_its_truth_says_so():
    scene = next(
        s
        for s in (make_scene("tuber", seed=k, varied=True) for k in range(40))
        if any(p.role == "pin" for p in s.primitives)
    )
    points = scene.sample_surface("tuber", n=4000)
    assert 0.012 < points[:, 2].min() < 0.04  # held 15-35 mm up
    pin = scene.primitive("pin")
    assert pin.length > points[:, 2].min()  # reaches into the flesh
    truth = scene.ground_truth()["tuber"]
    assert np.allclose(truth["centroid_m"], points.mean(axis=0), atol=0.004)


def test_an_off_centre_plant_keeps_its_truth():
    for seed in range(10):
        scene = make_scene("potted_plant", seed=seed, varied=True)
        truth = scene.ground_truth()
        if np.hypot(*truth["pot"]["centre_xy_m"]) > 0.005:
            break
    else:
        pytest.fail("no off-centre plant in 10 seeds")
    top = scene.sample_surface("leaf", "stem", n=20000)[:, 2].max()
    assert top <= truth["plant"]["height_above_turntable_m"] + 1e-4
    assert top > truth["plant"]["height_above_turntable_m"] - 0.01


def test_varied_camera_stays_within_the_rig_range():
    for seed in range(20):
        _, pose = varied_camera_for("potted_plant", seed)
        centre = -pose[:3, :3].T @ pose[:3, 3]
        assert 0.55 < np.hypot(centre[0], centre[1]) < 0.72
    with pytest.raises(ValueError):
        varied_camera_for("stems", 0)
