"""The simulated belt: randomised tubers riding at the belt speed, D405-like depth, per-tuber truth."""

from __future__ import annotations

import time

import numpy as np
import pytest

from agent.drivers.base import Trigger
from agent.drivers.sim.camera import SimRGBDCamera, SimRGBDOptions
from agent.drivers.sim.conveyor import ConveyorScene, d405_camera, d405_depth, tuber_mesh


def test_seeded_and_randomised():
    a, b, c = ConveyorScene(1, n_tubers=6), ConveyorScene(1, n_tubers=6), ConveyorScene(2, n_tubers=6)
    assert [t.body.axes for t in a.tubers] == [t.body.axes for t in b.tubers]
    assert [t.body.axes for t in a.tubers] != [t.body.axes for t in c.tubers]
    skins = {t.body.material.rgb for s in (a, c) for t in s.tubers}
    assert len(skins) == 12  # every tuber its own skin colour
    with pytest.raises(ValueError, match="belt_speed_mps"):
        ConveyorScene(0, belt_speed_mps=float("nan"))


def test_tubers_ride_at_the_belt_speed_and_neighbours_touch():
    scene = ConveyorScene(4, n_tubers=8, belt_speed_mps=1.1, touching_fraction=1.0)
    scene.at_time(0.0)
    x0 = {t["id"]: t["centroid_m"][0] for t in scene.ground_truth()["tubers"]}
    scene.at_time(0.25)
    x1 = {t["id"]: t["centroid_m"][0] for t in scene.ground_truth()["tubers"]}
    shared = set(x0) & set(x1)
    assert shared and all(x1[i] - x0[i] == pytest.approx(0.275, abs=1e-9) for i in shared)
    rng = np.random.default_rng(0)
    for first, second in zip(scene.tubers, scene.tubers[1:], strict=False):  # touching: surfaces meet
        pa = first.body.sample_local(4000, rng) @ first.rest[:3, :3].T + first.rest[:3, 3]
        pb = second.body.sample_local(4000, rng) @ second.rest[:3, :3].T + second.rest[:3, 3]
        gap = np.min(np.linalg.norm(pa[::4, None] - pb[None, ::4], axis=2))
        assert gap < 0.004


def test_d405_noise_grows_with_depth_and_leaves_holes_and_flying_pixels():
    rng = np.random.default_rng(0)
    fx = 653.76
    near, far = np.full((200, 300), 0.2, np.float32), np.full((200, 300), 0.45, np.float32)
    meas_near, meas_far = d405_depth(near, fx, rng), d405_depth(far, fx, rng)
    err_near = np.std(meas_near[meas_near > 0] - 0.2)
    err_far = np.std(meas_far[meas_far > 0] - 0.45)
    assert 0.0002 < err_near < 0.001  # ~0.4 mm at 20 cm
    assert 3.5 < err_far / err_near < 6.5  # sigma grows with z^2 (ratio 5.1)
    step = np.full((100, 200), 0.33, np.float32)
    step[:, 100:] = 0.30  # an object's left edge at column 100
    out = d405_depth(step, fx, rng)
    band = fx * 0.018 * (1 / 0.30 - 1 / 0.33)  # px of belt the right imager cannot see
    assert (out[:, 100 - int(band) + 1 : 100] == 0).mean() > 0.95 and (out[:, 40:80] > 0).mean() > 0.98
    edge = out[:, 99:102]
    assert np.any((edge > 0.305) & (edge < 0.325))  # flying pixels between the two surfaces


def test_pins_and_truth_records():
    scene = ConveyorScene(7, n_tubers=10, pin_fraction=1.0)
    scene.at_time(0.6)
    render = scene.render(d405_camera(320, 180), scene.world_to_cam())
    truth = scene.ground_truth()
    seen = [t for t in truth["tubers"] if t.get("visible_px", 0) > 50]
    assert seen and all(t["pin"]["head_diameter_m"] == 0.011 for t in seen)
    for t in seen:
        assert 30e-6 < t["volume_m3"] < 700e-6 and len(t["local_to_world"]) == 4
        verts, faces = tuber_mesh(t["shape"], 24, 48)
        assert faces.max() < len(verts)
    assert render.depth.dtype == np.float32 and render.color.shape == (180, 320, 3)


def test_sim_rgbd_camera_streams_the_belt():
    cam = SimRGBDCamera(
        "depth",
        SimRGBDOptions(
            scene="conveyor", width=320, height=180, seed=3, trigger_mode="software", belt_tubers=5
        ),
    )
    cam.open()
    fs = cam.grab(Trigger("t0", time.time_ns()), timeout=10)
    assert fs.intrinsics["fx"] == pytest.approx(653.76 / 4) and fs.ground_truth["scene"] == "conveyor"
    depth = fs.frames["depth"].image
    assert depth.dtype == np.uint16 and 300 < np.median(depth[depth > 0]) < 340  # belt 330 mm below
    assert fs.ground_truth["belt"]["speed_mps"] == 0.8
