"""RealsenseCamera with its real pyrealsense2 code path (RealsenseLink) running on a fake pyrealsense2."""

from __future__ import annotations

import time

import numpy as np
import pytest
from pydantic import ValidationError

from agent.drivers.base import CameraSettings, Trigger
from agent.drivers.realsense import HostClock, RealsenseCamera, RealsenseLink, RealsenseOptions
from agent.drivers.registry import driver_class
from agent.errors import DeviceDisconnected, DeviceRejected, DeviceTimeout, ProtocolError
from tests.cameras import fake_realsense
from tests.cameras.fake_realsense import FakeBus, FakeDevice

D405 = "230322270171"
D435I = "146322072630"


def trig(i=0):
    return Trigger(trigger_id=f"r:{i}", requested_ns=time.time_ns())


@pytest.fixture
def rig():
    bus = FakeBus(FakeDevice(D405, "D405"), FakeDevice(D435I, "D435i"))
    cams = []

    def make(**options):
        options.setdefault("width", 256)
        options.setdefault("height", 144)
        cam = RealsenseCamera(
            "rs", RealsenseOptions(**options), link_factory=lambda: RealsenseLink(bus.module())
        )
        cams.append(cam)
        return cam

    yield bus, make
    for cam in cams:
        cam.close()


def test_registry_entry_and_fake_uses_only_real_api_names():
    assert driver_class("realsense.rgbd") is RealsenseCamera
    rs = pytest.importorskip("pyrealsense2")
    for enum_name in (
        "stream",
        "format",
        "option",
        "camera_info",
        "timestamp_domain",
        "frame_metadata_value",
    ):
        for member in getattr(fake_realsense, enum_name):
            assert hasattr(getattr(rs, enum_name), member.name), f"rs.{enum_name}.{member.name}"
    for cls, methods in (
        (rs.pipeline, ("start", "stop", "try_wait_for_frames")),
        (rs.config, ("enable_device", "enable_stream")),
        (rs.device, ("query_sensors", "first_depth_sensor", "first_color_sensor", "get_info")),
        (rs.sensor, ("set_option", "get_option", "supports", "is_motion_sensor")),
        (rs.depth_sensor, ("get_depth_scale",)),
        (
            rs.frame,
            (
                "get_data",
                "get_timestamp",
                "get_frame_timestamp_domain",
                "get_frame_number",
                "supports_frame_metadata",
                "get_frame_metadata",
                "as_motion_frame",
                "get_profile",
            ),
        ),
        (rs.composite_frame, ("get_color_frame", "get_depth_frame")),
        (rs.motion_frame, ("get_motion_data",)),
        (rs.align, ("process",)),
        (rs.pipeline_profile, ("get_device", "get_stream")),
        (rs.video_stream_profile, ("get_intrinsics", "stream_type")),
        (rs.context, ("query_devices",)),
    ):
        for method in methods:
            assert hasattr(cls, method), f"{cls.__name__}.{method}"
    assert {"fx", "fy", "ppx", "ppy", "width", "height", "model", "coeffs"} <= set(dir(rs.intrinsics))


def test_options_refuse_bad_input():
    for bad in (
        {"fps": True},
        {"exposure_us": float("nan")},
        {"width": "1280"},
        {"serial": "x"},
        {"gain": 999},
    ):
        with pytest.raises(ValidationError):
            RealsenseOptions(**bad)


def test_d405_opens_by_serial_with_depth_in_mm_and_intrinsics(rig):
    bus, make = rig
    cam = make(serial=D405, exposure_us=5000, gain=16)
    cam.open()
    fs = cam.grab(trig(), timeout=2)
    color, depth = fs.frames["color"].image, fs.frames["depth"].image
    assert color.shape == (144, 256, 3) and tuple(color[0, 0]) == (1, 2, 3)
    # the D405 ships with 0.1 mm depth units: recorded depth is mm whatever the device's scale
    assert depth.dtype == np.uint16 and depth[10, 10] == 500 and depth[10, 200] == 450
    assert fs.extra["depth_scale_m"] == pytest.approx(1e-4) and fs.extra["aligned_to"] == "color"
    assert fs.intrinsics["fx"] == pytest.approx(0.51 * 256) and fs.intrinsics["cy"] == pytest.approx(71.3)
    assert fs.settings["exposure_us"] == 5000 and fs.settings["auto_exposure"] is False
    assert abs(fs.frames["color"].capture_ns - time.time_ns()) < 1e9
    assert cam.probe()["model"] == "Intel RealSense D405"
    # D405: the colour controls are depth-sensor options in microseconds
    dev = bus.devices[0]
    assert ("exposure", 5000.0) in dev.set_calls


def test_d435i_rgb_units_snapping_alignment_and_imu(rig):
    bus, make = rig
    cam = make(serial=D435I, exposure_us=6000, gain=64, imu=True, global_time=False)
    cam.open()
    dev = bus.devices[1]
    assert ("exposure", 60.0) in dev.set_calls  # 100 us units on the RGB sensor
    time.sleep(0.01)
    fs = cam.grab(trig(), timeout=2)
    assert fs.settings["exposure_us"] == 7800  # snapped to the sensor's table (78 x 100 us), read back
    assert fs.extra["settings_adjusted"]["exposure_us"] == [6000, 7800]
    depth = fs.frames["depth"].image
    assert depth[10, 127] == 500 and depth[10, 128] == 450  # aligned: the step sits where colour has it
    assert fs.extra["timestamp_domain"] == "hardware_clock"
    assert abs(fs.frames["color"].capture_ns - time.time_ns()) < 1e9  # mapped to the host clock
    imu = fs.extra["imu"]
    assert imu and imu[0]["accel_mps2"][1] == pytest.approx(-9.81) and imu[0]["gyro_rps"] is not None


def test_imu_refused_on_a_d405(rig):
    bus, make = rig
    cam = make(serial=D405, imu=True)
    with pytest.raises(DeviceDisconnected, match="has no IMU"):
        cam.open()


def test_settings_take_a_few_frames_and_are_read_back(rig):
    bus, make = rig
    cam = make(serial=D405, settings_tolerance=0.0)
    cam.open()
    gen = cam.grab(trig(), timeout=2).extra["settings_generation"]
    back = cam.configure(CameraSettings(exposure_us=2500, gain=32, white_balance_k=5000))
    assert back.exposure_us == 2500 and back.gain == 32 and back.white_balance_k == 5000
    fs = cam.grab(trig(1), timeout=2)
    assert fs.frames["color"].image[5, 5, 0] == 25 and fs.extra["settings_generation"] == gen + 1
    before = cam.settings()
    for bad, match in (
        (CameraSettings(exposure_us=40_000), "exposure"),
        (CameraSettings(gain=300), "gain"),
        (CameraSettings(white_balance_k=9000), "white balance"),
        (CameraSettings(width=640, height=480), "fixed"),
        (CameraSettings(trigger_mode="external"), "trigger"),
    ):
        with pytest.raises(DeviceRejected, match=match):
            cam.configure(bad)
    assert cam.settings() == before and cam.health()["rejected_settings"] == 5


def test_silence_times_out_and_bad_sets_are_counted(rig):
    bus, make = rig
    cam = make(serial=D405)
    cam.open()
    dev = bus.devices[0]
    dev.silent = True
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout):
        cam.grab(trig(), timeout=0.3)
    assert time.monotonic() - t0 < 1.0
    dev.silent = False
    dev.bad_sets = 2
    cam.grab(trig(1), timeout=2)
    assert cam.health()["bad_frames"] == 2
    dev.bad_sets = 10_000
    with pytest.raises(ProtocolError, match="depth is"):
        cam.grab(trig(2), timeout=0.3)


def test_frame_gaps_are_counted(rig):
    bus, make = rig
    cam = make(serial=D405)
    cam.open()
    cam.grab(trig(), timeout=2)
    bus.devices[0].lose_frames = 3
    assert cam.grab(trig(1), timeout=2).extra["sequence_gaps"] == 3


def test_unplug_is_reported_at_once_and_reopened_by_serial(rig):
    bus, make = rig
    cam = make(serial=D405, exposure_us=5000)
    cam.open()
    cam.grab(trig(), timeout=2)
    dev = bus.devices[0]
    dev.present = False
    with pytest.raises(DeviceDisconnected, match="no longer on the USB bus"):
        cam.grab(trig(1), timeout=0.5)
    assert cam.health()["connected"] is False
    with pytest.raises(DeviceDisconnected, match=f"cannot open RealSense {D405}"):
        cam.grab(trig(2), timeout=1)
    bus.devices.reverse()  # another camera is enumerated first now
    dev.present = True
    dev.reset_options()  # it rebooted with its defaults
    fs = cam.grab(trig(3), timeout=2)
    assert fs.extra["hardware_id"] == D405 and fs.extra["connection_epoch"] == 2
    assert fs.settings["exposure_us"] == 5000 and cam.health()["reconnects"] == 1


def test_hardware_clock_offset_follows_the_lower_envelope():
    clock = HostClock()
    assert clock.to_host_ns(1000.0, "hardware_clock", arrival_ns=5_000_000_000) == 5_000_000_000
    # a later frame that arrived with less transfer delay tightens the offset
    assert clock.to_host_ns(1100.0, "hardware_clock", arrival_ns=5_090_000_000) == 5_090_000_000
    assert clock.to_host_ns(1200.0, "hardware_clock", arrival_ns=5_250_000_000) == 5_190_000_000
    assert clock.to_host_ns(1234.5, "global_time") == 1_234_500_000


def test_missing_pyrealsense2_is_one_clear_line(monkeypatch):
    import builtins

    from agent.drivers import realsense
    from agent.errors import DeviceUnavailable

    real_import = builtins.__import__

    def no_rs(name, *args, **kwargs):
        if name == "pyrealsense2":
            raise ImportError("No module named 'pyrealsense2'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_rs)
    cam = realsense.RealsenseCamera("belt_cam", RealsenseOptions())
    with pytest.raises(DeviceUnavailable, match=r"\[belt_cam\] pyrealsense2 is not installed"):
        cam.open()


def test_conveyor_config_d405_profile_with_the_real_d405_intrinsics(shared_data):
    import json
    from pathlib import Path

    from agent.config import load_config
    from agent.drivers.registry import build_devices

    config = load_config(Path(__file__).resolve().parents[2] / "config" / "conveyor_rgbd.toml")
    cam = build_devices(config)["depth"]
    assert isinstance(cam, RealsenseCamera) and (cam.options.width, cam.options.height) == (1280, 720)
    real = json.loads(
        (shared_data / "realsense_d405_intrinsics/data/potato_example/realsense/intrinsic.json").read_text()
    )
    k = real["intrinsic_matrix"]  # column-major
    dev = FakeDevice(real["serial_number"], "D405", width=real["width"], height=real["height"])
    dev.intrinsics = {"fx": k[0], "fy": k[4], "ppx": k[6], "ppy": k[7]}
    dev.depth_scale = 1.0 / real["depth_scale"]
    bus = FakeBus(dev)
    cam.link_factory = lambda: RealsenseLink(bus.module())
    cam.open()
    try:
        fs = cam.grab(trig(), timeout=5)
    finally:
        cam.close()
    assert fs.intrinsics["fx"] == pytest.approx(653.7627) and fs.intrinsics["cy"] == pytest.approx(366.0647)
    assert fs.frames["depth"].image.shape == (720, 1280) and fs.frames["depth"].image[0, 0] == 500
