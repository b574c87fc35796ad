"""Simulated stereo and RGB-D cameras: geometry checked against the renderer's own depth."""

from __future__ import annotations

import time

import numpy as np
import pytest

from agent.drivers.base import CameraSettings, Trigger
from agent.drivers.registry import DeviceContext, driver_class
from agent.drivers.sim.camera import (
    SimCamera,
    SimRGBDCamera,
    SimRGBDOptions,
    SimStereoCamera,
    SimStereoOptions,
)
from agent.drivers.sim.turntable import SimTurntable
from agent.errors import DeviceDisconnected, DeviceRejected, DeviceTimeout


def trig(i=0):
    return Trigger(trigger_id=f"r:{i}", requested_ns=time.time_ns())


def test_registry_resolves_the_sim_camera_kinds():
    assert driver_class("sim.camera") is SimCamera
    assert driver_class("sim.stereo") is SimStereoCamera
    assert driver_class("sim.rgbd") is SimRGBDCamera


def test_stereo_pair_is_rectified_with_the_stated_baseline():
    cam = SimStereoCamera(
        "st",
        SimStereoOptions(
            scene="stems", width=320, height=180, baseline_mm=38, depth_stream=True, noise_sigma=0
        ),
    )
    cam.open()
    fs = cam.grab(trig(), timeout=10)
    left, right, depth = (fs.frames[s].image for s in ("left", "right", "depth"))
    assert left.shape == right.shape == (180, 320, 3) and depth.dtype == np.uint16
    assert fs.frames["left"].capture_ns == fs.frames["right"].capture_ns
    calib = fs.extra["stereo"]
    assert calib["baseline_m"] == pytest.approx(0.038) and calib["rectified"]
    fx = calib["K"][0][0]
    # every surface pixel of the left view appears in the right view on the same row, d = fx * b / Z
    ys, xs = np.nonzero(depth > 0)
    d = fx * calib["baseline_m"] / (depth[ys, xs] / 1000.0)
    xr = np.rint(xs - d).astype(int)
    keep = (xr >= 0) & (xr < 320)
    ys, xs, xr = ys[keep], xs[keep], xr[keep]
    matched = np.abs(left[ys, xs].astype(int) - right[ys, xr].astype(int)).mean()
    unshifted = np.abs(left[ys, xs].astype(int) - right[ys, xs].astype(int)).mean()
    assert matched < 0.35 * unshifted, (matched, unshifted)
    assert fs.ground_truth["scene"] == "stems"


def test_rgbd_depth_is_aligned_metric_and_noisy_per_frame():
    cam = SimRGBDCamera(
        "d", SimRGBDOptions(scene="tuber", width=320, height=180, trigger_mode="software", depth_noise_mm=1.0)
    )
    cam.open()
    a = cam.grab(trig(0), timeout=10)
    b = cam.grab(trig(1), timeout=10)
    ca, da = a.frames["color"].image, a.frames["depth"].image
    assert (
        ca.shape == (180, 320, 3)
        and da.dtype == np.uint16
        and a.frames["depth"].extra["depth_scale_m"] == 0.001
    )
    render = cam._scene.render(
        cam._camera, np.asarray(a.extra["camera_pose"]["world_to_cam"]), outputs=("depth", "object_id")
    )
    truth_mm = render.depth * 1000
    surface = render.depth > 0
    assert np.array_equal(da > 0, surface)  # aligned: depth exactly where colour shows a surface
    assert np.abs(da[surface] - truth_mm[surface]).mean() < 2.0  # 1 mm noise
    assert 0.05 < np.mean(da[surface] != b.frames["depth"].image[surface])  # fresh noise each frame
    assert not np.array_equal(ca, b.frames["color"].image)
    assert a.intrinsics["fx"] > 0 and a.ground_truth["scene"] == "tuber"


def test_rgbd_free_run_counts_frames_nobody_fetched():
    cam = SimRGBDCamera("d", SimRGBDOptions(scene="tuber", width=160, height=90, fps=50))
    cam.open()
    first = cam.grab(trig(0), timeout=1).frames["color"].sequence
    second = cam.grab(trig(1), timeout=1).frames["color"].sequence
    assert second == first + 1 and cam.dropped == 0  # a prompt reader gets every frame
    time.sleep(0.1)  # five frame periods pass unread
    third = cam.grab(trig(2), timeout=1).frames["color"].sequence
    assert third - second >= 4 and cam.dropped == third - second - 1
    assert cam.health()["dropped"] == cam.dropped
    with pytest.raises(DeviceRejected):
        cam.configure(CameraSettings(fps=60))


def test_rgbd_follows_the_turntable_and_reports_imu():
    ctx = DeviceContext(rig_id="t")
    table = SimTurntable("tt", SimTurntable.Options(speed_dps=3600, settle_s=0), ctx)
    ctx.devices["tt"] = table
    table.open()
    cam = SimRGBDCamera(
        "d",
        SimRGBDOptions(scene="tuber", width=160, height=90, stage="tt", imu=True, trigger_mode="software"),
        ctx,
    )
    cam.open()
    a = cam.grab(trig(0), timeout=10)
    table.rotate_to(90)
    b = cam.grab(trig(1), timeout=10)
    assert b.ground_truth["turntable_deg"] == pytest.approx(90)
    assert np.mean(a.frames["depth"].image != b.frames["depth"].image) > 0.05
    samples = b.extra["imu"]
    assert samples and abs(np.linalg.norm(samples[0]["accel_mps2"]) - 9.81) < 0.2


def test_rgbd_injected_timeouts():
    cam = SimRGBDCamera(
        "d", SimRGBDOptions(scene="tuber", width=64, height=36, fail_every=2, trigger_mode="software")
    )
    cam.open()
    cam.grab(trig(0), timeout=5)
    with pytest.raises(DeviceTimeout):
        cam.grab(trig(1), timeout=5)


def test_sim_camera_can_vanish_and_come_back_on_the_next_grab():
    cam = SimStereoCamera("st", SimStereoOptions(scene="stems", width=64, height=36, vanish_at=[2]))
    cam.open()
    assert cam.grab(trig(0), timeout=5).extra["connection_epoch"] == 1
    with pytest.raises(DeviceDisconnected, match="vanished"):
        cam.grab(trig(1), timeout=5)
    assert cam.health()["connected"] is False
    fs = cam.grab(trig(2), timeout=5)
    assert fs.extra["connection_epoch"] == 2 and cam.health()["reconnects"] == 1 and cam.health()["ok"]
