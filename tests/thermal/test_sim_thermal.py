"""The simulated thermal camera: temperatures from the rig pose, 0.1 degC steps, truth in the metadata."""

from __future__ import annotations

import numpy as np
import pytest

from agent.drivers.base import CameraSettings, Trigger
from agent.drivers.registry import DeviceContext, driver_class
from agent.drivers.sim.thermal import SimThermalCamera
from agent.errors import DeviceRejected, DeviceTimeout


class FakeGantry:
    role = "stage"

    def __init__(self):
        self.xyz = (0.0, 0.0, 0.0)

    def pose(self):
        return {"x_mm": self.xyz[0], "y_mm": self.xyz[1], "z_mm": self.xyz[2], "confirmed": True}


def _camera(**options):
    gantry = FakeGantry()
    ctx = DeviceContext(rig_id="sim", devices={"gantry": gantry})
    cls = driver_class("sim.thermal")
    assert cls is SimThermalCamera
    camera = cls("ir", cls.Options(stage="gantry", **options), ctx)
    ctx.devices["ir"] = camera
    camera.open()
    return camera, gantry


def test_frames_are_quantised_temperatures_with_truth():
    camera, _ = _camera()
    fs = camera.grab(Trigger("t1", 0), timeout=10.0)
    temp = fs.frames["thermal"].image
    assert temp.shape == (288, 384) and temp.dtype == np.float32
    np.testing.assert_allclose(temp * 10, np.round(temp * 10), atol=1e-3)  # 0.1 degC steps
    truth = fs.ground_truth["canopy"]
    assert truth["wet_ref_temp_c"] < truth["air_temp_c"] < truth["dry_ref_temp_c"]
    # the wet reference is the coldest thing in view; soil (most of the frame) warmer than the canopy
    assert abs(float(temp.min()) - truth["wet_ref_temp_c"]) < 0.3
    assert float(np.median(temp)) > truth["canopy_mean_temp_c"]
    geometry = np.array(fs.ground_truth["thermal_geometry"]["thermal_from_colour"])
    assert geometry.shape == (4, 4) and np.allclose(geometry[:3, :3] @ geometry[:3, :3].T, np.eye(3))
    assert fs.intrinsics["width"] == 384 and fs.frames["preview"].image.shape == (288, 384, 3)


def test_gantry_pose_moves_the_view_and_faults_are_injected():
    camera, gantry = _camera(fail_every=3)
    first = camera.grab(Trigger("t1", 0), 10.0).frames["thermal"].image
    gantry.xyz = (60.0, 0.0, 0.0)  # 60 mm along x: f * 0.06 / z = 20 px at the ground (1.2 m), 25 on leaves
    moved = camera.grab(Trigger("t2", 0), 10.0).frames["thermal"].image
    assert not np.array_equal(first, moved)
    shift = min(range(10, 31), key=lambda s: float(np.mean(np.abs(first[:, s:] - moved[:, :-s]))))
    assert 18 <= shift <= 27
    with pytest.raises(DeviceTimeout):
        camera.grab(Trigger("t3", 0), 10.0)
    assert camera.health()["dropped"] == 1
    with pytest.raises(DeviceRejected):
        camera.configure(CameraSettings(exposure_us=100))
