"""The simulated greenhouse: randomised per seed, truth consistent with the geometry, the loop closes, the
IMU reads what the motion implies (plus BMI055-like noise and bias), D435i-like depth noise, and
``sim.rgbd`` with ``scene = "greenhouse"`` streams it with IMU samples."""

from __future__ import annotations

import numpy as np
import pytest

from agent.drivers.base import Trigger
from agent.drivers.sim.camera import SimRGBDCamera, SimRGBDOptions
from agent.drivers.sim.greenhouse import GreenhouseScene, d435i_camera
from agent.drivers.sim.greenhouse_motion import GRAVITY


@pytest.fixture(scope="module")
def scene():
    return GreenhouseScene(5, row_length_m=1.2)


def test_rows_differ_by_seed_and_fruit_obey_the_bounds(scene):
    other = GreenhouseScene(6, row_length_m=1.2).truth()
    truth = scene.truth()
    assert [p["height_m"] for p in truth["plants"]] != [p["height_m"] for p in other["plants"]]
    radii = np.array([f["radius_m"] for f in truth["fruits"] + other["fruits"]])
    assert radii.min() >= 0.023 and radii.max() <= 0.030
    assert {f["colour_class"] for f in truth["fruits"] + other["fruits"]} >= {"red", "green"}
    for p in truth["plants"]:
        assert 0.6 < p["height_m"] < 1.1 and p["canopy_width_m"] > 0.1 and p["volume_m3"] > 0.003
    # truth is what the geometry says: the same seed gives the same row
    assert GreenhouseScene(5, row_length_m=1.2).truth() == truth


def test_the_path_is_a_closed_loop_round_the_row(scene):
    t = np.linspace(0, scene.duration_s(), 400)
    c2w = scene.motion.cam_to_world(t)
    assert np.linalg.norm(c2w[0, :3, 3] - c2w[-1, :3, 3]) < 0.01
    step = np.linalg.norm(np.diff(c2w[:, :3, 3], axis=0), axis=1).sum()
    assert step == pytest.approx(scene.path.length, rel=0.02)
    # the camera always looks at the row (its optical axis points towards y = 0 on the straights)
    forward = c2w[:, :3, 2]
    pos = c2w[:, :3, 3]
    straight = np.abs(np.abs(pos[:, 1]) - scene.params["aisle_m"]) < 0.01
    assert np.all(np.sign(forward[straight, 1]) == -np.sign(pos[straight, 1]))


def test_imu_reads_gravity_turn_rate_noise_and_bias(scene):
    imu = scene.imu
    samples = imu.samples(2.0, 4.0)  # on the first straight
    assert len(samples) == 400  # 200 Hz
    acc = np.array([s["accel_mps2"] for s in samples])
    gyro = np.array([s["gyro_rps"] for s in samples])
    assert np.linalg.norm(acc.mean(axis=0)) == pytest.approx(GRAVITY, abs=0.5)
    # camera y points down: gravity's reaction reads along -y
    assert acc.mean(axis=0)[1] < -9.0
    force, rate = imu.true_rates(np.array([s["t_s"] for s in samples]))
    gyro_error, accel_error = gyro - rate, acc - force
    # BMI055: 0.014 deg/s/sqrt(Hz) and 150 ug/sqrt(Hz) at 200 Hz, plus each unit's own bias
    assert gyro_error.std(axis=0) == pytest.approx(np.full(3, np.radians(0.014) * 200**0.5), rel=0.25)
    assert accel_error.std(axis=0) == pytest.approx(np.full(3, 150e-6 * GRAVITY * 200**0.5), rel=0.25)
    assert np.allclose(gyro_error.mean(axis=0), imu.gyro_bias0, atol=0.001)
    assert np.all(np.abs(imu.gyro_bias0) >= np.radians(0.1))
    # in the half circle round the row's end the vehicle yaws at v / r about world up = camera -y
    s_turn = scene.path.row_length_m + 2 * scene.path.margin_m + 0.5 * np.pi * scene.path.aisle_m
    t_turn = float(np.interp(s_turn, scene.motion._grid_s, scene.motion._grid_t))
    g = np.array([s["gyro_rps"] for s in imu.samples(t_turn - 0.1, t_turn + 0.1)])
    assert -g.mean(axis=0)[1] == pytest.approx(0.3 / scene.params["aisle_m"], rel=0.2)


def test_depth_noise_grows_with_distance(scene):
    cam = d435i_camera(320, 240)
    scene.at_time(1.0)
    a = scene.render(cam, scene.world_to_cam()).depth
    scene.at_time(1.0)
    b = scene.render(cam, scene.world_to_cam()).depth
    both = (a > 0) & (b > 0)
    diff = (a - b)[both]
    z = a[both]
    near, far = np.median(np.abs(diff[z < 1.0])), np.median(np.abs(diff[(z > 1.8) & (z < 3)]))
    assert far > 2.5 * near > 0  # sigma grows with z^2
    assert (a == 0).mean() > 0.02  # holes (sky, edges, dropout)


def test_sim_rgbd_streams_the_greenhouse_with_imu():
    cam = SimRGBDCamera(
        "oak", SimRGBDOptions(scene="greenhouse", width=160, height=120, fps=15.0, imu=True, seed=2)
    )
    cam.open()
    try:
        fs1 = cam.grab(Trigger("t1", 0), timeout=10)
        fs2 = cam.grab(Trigger("t2", 0), timeout=10)
        scene_pose = cam._scene.world_to_cam()  # the vehicle's pose at the last frame's time
        later = cam._scene.world_to_cam(6.0)  # after the standstill it has driven off
    finally:
        cam.close()
    assert fs1.frames["depth"].image.shape == (120, 160) and fs1.frames["color"].image.shape == (120, 160, 3)
    assert fs2.extra["imu"] and all(len(s["gyro_rps"]) == 3 for s in fs2.extra["imu"])
    assert fs2.ground_truth["scene"] == "greenhouse" and "cam_to_world" in fs2.ground_truth
    w2 = np.array(fs2.extra["camera_pose"]["world_to_cam"])
    assert np.allclose(w2, scene_pose) and not np.allclose(w2, later)
    stamps = np.array([s["t_ns"] for s in fs2.extra["imu"]])
    assert np.allclose(np.diff(stamps), 5e6, atol=1e4)  # 200 Hz, on one clock
