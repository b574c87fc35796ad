"""PiCamera through a faithful fake of the Picamera2 object."""

from __future__ import annotations

import builtins
import time

import pytest

from agent.drivers.base import CameraSettings, Trigger
from agent.drivers.picamera import PiCamera, PiCameraOptions
from agent.drivers.registry import driver_class
from agent.errors import DeviceDisconnected, DeviceRejected, DeviceTimeout, DeviceUnavailable, ProtocolError
from tests.cameras.fake_picamera2 import FakeBoard, FakeSensor

HQ = "/base/axi/pcie@120000/rp1/i2c@88000/imx477@1a"
CAM3 = "/base/axi/pcie@120000/rp1/i2c@80000/imx708@1a"


def trig(i=0):
    return Trigger(trigger_id=f"r:{i}", requested_ns=time.time_ns())


@pytest.fixture
def board():
    hq = FakeSensor(HQ, width=640, height=480)
    return hq, FakeBoard.install(hq)


def make(cls, **options):
    options.setdefault("width", 640)
    options.setdefault("height", 480)
    return PiCamera("pi", PiCameraOptions(**options), picamera2_class=cls)


def test_registry_entry():
    assert driver_class("picamera") is PiCamera


def test_missing_picamera2_is_a_clear_error(monkeypatch):
    real_import = builtins.__import__

    def no_picamera2(name, *args, **kwargs):
        if name == "picamera2":
            raise ImportError("No module named 'picamera2'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_picamera2)
    cam = PiCamera("pi", PiCameraOptions())
    with pytest.raises(DeviceUnavailable, match="apt install python3-picamera2") as info:
        cam.open()
    assert info.value.device == "pi"


def test_open_identifies_by_libcamera_id_and_applies_manual_controls(board):
    hq, Fake = board
    cam = make(Fake, exposure_us=300, gain=2.0, colour_gains=(2.1, 1.7), auto_white_balance=False)
    cam.open()
    assert cam.hardware_id == HQ and cam.model == "imx477"
    assert cam.cam.control_log[0] == {
        "AeEnable": False,
        "ExposureTime": 300,
        "AnalogueGain": 2.0,
        "AwbEnable": False,
        "ColourGains": (2.1, 1.7),
    }
    fs = cam.grab(trig(), timeout=2)
    img = fs.frames["color"].image
    assert img.shape == (480, 640, 3) and tuple(img[0, 0]) == (30, 20, 10)  # BGR in memory -> RGB
    # read back from the frame metadata: 300 us is 21 whole 14 us lines = 294 us
    assert fs.settings["exposure_us"] == 294 and fs.settings["gain"] == 2.0
    assert fs.settings["auto_exposure"] is False and fs.settings["auto_white_balance"] is False
    assert fs.extra["colour_gains"] == [2.1, 1.7] and fs.extra["sensor_temperature_c"] == 41.0
    assert abs(fs.frames["color"].capture_ns - time.time_ns()) < 1e9


def test_settings_change_is_visible_in_the_next_frame_set(board):
    hq, Fake = board
    cam = make(Fake, exposure_us=1000)
    cam.open()
    first = cam.grab(trig(), timeout=2)
    readback = cam.configure(CameraSettings(exposure_us=5000, gain=3.3))
    assert readback.exposure_us == 4998 and readback.gain == 3.3125  # sensor-quantised values
    fs = cam.grab(trig(1), timeout=2)
    assert fs.settings["exposure_us"] == 4998 and fs.settings["gain"] == 3.3125
    assert fs.extra["settings_generation"] == first.extra["settings_generation"] + 1
    assert fs.frames["color"].image[5, 5, 0] == int(4998 * 3.3125 / 400)


def test_rejected_settings_change_nothing(board):
    hq, Fake = board
    cam = make(Fake)
    cam.open()
    sent = len(cam.cam.control_log)
    before = cam.settings()
    for bad, match in (
        (CameraSettings(gain=40.0), "AnalogueGain"),
        (CameraSettings(exposure_us=50), "ExposureTime"),
        (CameraSettings(white_balance_k=5000), "colour gains"),
        (CameraSettings(width=1920, height=1080), "fixed"),
    ):
        with pytest.raises(DeviceRejected, match=match):
            cam.configure(bad)
    assert len(cam.cam.control_log) == sent and cam.settings() == before
    del cam.cam.camera_controls["AeEnable"]  # a sensor without auto exposure
    with pytest.raises(DeviceRejected, match="no AeEnable"):
        cam.configure(CameraSettings(auto_exposure=True))


def test_configured_size_the_camera_cannot_give_is_refused(board):
    hq, Fake = board
    cam = make(Fake, width=650)  # libcamera aligns it to 640
    with pytest.raises(DeviceRejected, match="gives 640x480"):
        cam.open()


def test_timeout_bad_frames_and_stale_buffers(board):
    hq, Fake = board
    cam = make(Fake)
    cam.open()
    hq.hang = True
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout):
        cam.grab(trig(), timeout=0.2)
    assert time.monotonic() - t0 < 0.6
    hq.hang = False
    hq.bad_frames = 2
    cam.grab(trig(1), timeout=2)
    assert cam.health()["bad_frames"] == 2 and cam.health()["timeouts"] == 1
    hq.queued_old = 2  # frames exposed before the trigger wait in the buffers
    discarded = cam.health()["stale_discarded"]
    t = trig(2)
    fs = cam.grab(t, timeout=2)
    assert fs.frames["color"].capture_ns >= t.requested_ns - 1e6
    assert cam.health()["stale_discarded"] - discarded == 2
    assert cam.cam.outstanding == 0  # every request went back to libcamera
    hq.bad_frames = 10_000
    with pytest.raises(ProtocolError):
        cam.grab(trig(3), timeout=0.2)


def test_vanished_camera_reported_at_once_and_reopened_by_id(board):
    hq, Fake = board
    cam = make(Fake, exposure_us=2000)
    cam.open()
    cam.grab(trig(), timeout=2)
    hq.present = False
    t0 = time.monotonic()
    with pytest.raises(DeviceDisconnected):
        cam.grab(trig(1), timeout=5)
    assert time.monotonic() - t0 < 1.0 and cam.health()["connected"] is False
    with pytest.raises(DeviceDisconnected, match="not connected"):
        cam.grab(trig(2), timeout=1)
    # a Camera Module 3 now sits on connector 0, the HQ camera comes back as camera 1
    cam3 = FakeSensor(CAM3, model="imx708", width=640, height=480)
    FakeBoard.install(cam3, hq)
    hq.present = True
    fs = cam.grab(trig(3), timeout=2)
    assert cam.cam.sensor is hq and fs.extra["model"] == "imx477"
    assert fs.extra["connection_epoch"] == 2 and fs.settings["exposure_us"] == 1988  # config reapplied
