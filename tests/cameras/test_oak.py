"""OakCamera through a faithful fake of its depthai seam; the host-side Sync node runs for real."""

from __future__ import annotations

import datetime
import time

import depthai as dai
import numpy as np
import pytest

from agent.drivers.base import CameraSettings, Trigger
from agent.drivers.oak import OakCamera, OakOptions, build_sync, control_for, xlink_lost
from agent.drivers.registry import driver_class
from agent.errors import DeviceDisconnected, DeviceRejected, DeviceTimeout, ProtocolError
from tests.cameras.fake_oak import FakeOakBus, FakeOakDevice

OURS = "14442C10D13EABCE00"


def trig(i=0):
    return Trigger(trigger_id=f"r:{i}", requested_ns=time.time_ns())


@pytest.fixture
def rig():
    dev = FakeOakDevice(OURS)
    bus = FakeOakBus(dev)
    cams = []

    def make(**options):
        options.setdefault("width", 160)
        options.setdefault("height", 90)
        cam = OakCamera("oak", OakOptions(**options), link_factory=bus.link)
        cams.append(cam)
        return cam

    yield dev, bus, make
    for cam in cams:
        cam.close()


def test_registry_entry():
    assert driver_class("oak.rgbd") is OakCamera


def test_host_side_sync_node_groups_by_timestamp_for_real():
    pipeline = dai.Pipeline(False)
    sync = build_sync(pipeline, ("color", "depth"), threshold_ms=10, on_host=True)
    inputs = {s: sync.inputs[s].createInputQueue() for s in ("color", "depth")}
    out = sync.out.createOutputQueue(maxSize=4, blocking=False)
    pipeline.start()
    try:
        base = dai.Clock.now()

        def send(stream, offset_ms, seq):
            f = dai.ImgFrame()
            f.setTimestamp(base + datetime.timedelta(milliseconds=offset_ms))
            f.setSequenceNum(seq)
            inputs[stream].send(f)

        send("color", 0, 1)
        send("depth", 30, 1)  # 30 ms apart: no group
        assert out.get(datetime.timedelta(milliseconds=200)) is None
        send("color", 33, 2)  # within 10 ms of the depth frame: grouped
        group = {name: msg.getSequenceNum() for name, msg in out.get(datetime.timedelta(seconds=1))}
        assert group == {"color": 2, "depth": 1}
    finally:
        pipeline.stop()


def test_controls_are_real_camera_control_messages():
    ctrl = control_for(CameraSettings(exposure_us=5000, gain=4, white_balance_k=4500))
    assert ctrl.getCommand(dai.CameraControl.Command.AE_MANUAL)
    assert ctrl.getExposureTime() == datetime.timedelta(microseconds=5000) and ctrl.getSensitivity() == 400
    assert ctrl.wbColorTemp == 4500
    auto = control_for(CameraSettings(auto_exposure=True, auto_white_balance=True))
    assert auto.getCommand(dai.CameraControl.Command.AE_AUTO) and auto.getCommand(
        dai.CameraControl.Command.AWB_MODE
    )
    assert control_for(CameraSettings()) is None


def test_xlink_errors_are_recognised():
    assert xlink_lost(RuntimeError("Couldn't read data from stream: 'sync' (X_LINK_ERROR)"))
    assert not xlink_lost(ValueError("bad argument"))
    pipeline = dai.Pipeline(False)
    sync = build_sync(pipeline, ("a", "b"), 10, on_host=True)
    q = sync.out.createOutputQueue()
    q.close()
    with pytest.raises(Exception) as info:
        q.get(datetime.timedelta(milliseconds=10))
    assert xlink_lost(info.value)


def test_frame_set_colour_depth_timestamps_and_readback(rig):
    dev, bus, make = rig
    cam = make(exposure_us=5000, iso=400, imu=True)
    cam.open()
    assert cam.hardware_id == OURS
    t = trig()
    fs = cam.grab(t, timeout=2)
    color, depth = fs.frames["color"], fs.frames["depth"]
    assert color.image.shape == (90, 160, 3) and color.image.dtype == np.uint8
    assert tuple(color.image[0, 0]) == (3, 2, 1)  # BGR from the device, RGB in the frame set
    assert depth.image.dtype == np.uint16 and depth.image[50, 100] == 800 and depth.image[50, 10] == 0
    assert color.sequence == depth.sequence
    assert t.requested_ns - 2e6 <= color.capture_ns <= time.time_ns()  # host wall clock
    assert color.device_ts_ns is not None and color.device_ts_ns != color.capture_ns
    assert (
        fs.settings["exposure_us"] == 5000
        and fs.settings["gain"] == 4.0
        and fs.settings["auto_exposure"] is False
    )
    assert fs.intrinsics["fx"] == 100.0 and fs.extra["baseline_m"] == 0.075
    imu = fs.extra["imu"]
    assert (
        imu and imu[0]["accel_mps2"][1] == pytest.approx(-9.81) and abs(imu[0]["t_ns"] - time.time_ns()) < 1e9
    )


def test_settings_take_effect_at_the_next_frame_set_with_device_values(rig):
    dev, bus, make = rig
    cam = make(settings_tolerance=0.0)  # any difference from the request is reported
    cam.open()
    gen = cam.grab(trig(), timeout=2).extra["settings_generation"]
    readback = cam.configure(CameraSettings(exposure_us=3333, gain=8))
    sent = dev.controls_received[-1]
    assert sent.getExposureTime() == datetime.timedelta(microseconds=3333) and sent.getSensitivity() == 800
    assert readback.exposure_us == 3330 and readback.gain == 8.0  # the sensor's 10 us steps, read back
    fs = cam.grab(trig(1), timeout=2)
    assert fs.settings["exposure_us"] == 3330 and fs.extra["settings_generation"] == gen + 1
    assert fs.extra["settings_adjusted"]["exposure_us"] == [3333, 3330]
    assert fs.frames["color"].image[5, 5, 0] == 33  # pixels exposed with the new setting


def test_settings_the_device_cannot_take_are_rejected_before_sending(rig):
    dev, bus, make = rig
    cam = make()
    cam.open()
    sent = len(dev.controls_received)
    before = cam.settings()
    for bad, match in (
        (CameraSettings(exposure_us=40_000), "exposure"),
        (CameraSettings(gain=32), "ISO"),
        (CameraSettings(white_balance_k=500), "white balance"),
        (CameraSettings(width=1920, height=1080), "fixed"),
        (CameraSettings(trigger_mode="external"), "trigger mode"),
    ):
        with pytest.raises(DeviceRejected, match=match):
            cam.configure(bad)
    assert len(dev.controls_received) == sent and cam.settings() == before
    assert cam.health()["rejected_settings"] == 5


def test_silence_times_out_within_the_deadline(rig):
    dev, bus, make = rig
    cam = make()
    cam.open()
    dev.silent = True
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout):
        cam.grab(trig(), timeout=0.3)
    assert time.monotonic() - t0 < 1.0
    dev.silent = False
    cam.grab(trig(1), timeout=2)
    assert cam.health()["timeouts"] == 1 and cam.health()["ok"]


def test_malformed_groups_are_dropped_and_counted(rig):
    dev, bus, make = rig
    cam = make()
    cam.open()
    dev.bad_groups = 2
    fs = cam.grab(trig(), timeout=2)
    assert fs.frames["depth"].image.shape == (90, 160)
    assert cam.health()["bad_frames"] == 2
    dev.bad_groups = 10_000
    with pytest.raises(ProtocolError, match="depth is 80x45"):
        cam.grab(trig(1), timeout=0.3)


def test_queued_frames_from_before_the_trigger_are_not_used(rig):
    dev, bus, make = rig
    cam = make()
    cam.open()
    cam.grab(trig(), timeout=2)
    dev.backlog = 3
    discarded = cam.health()["stale_discarded"]
    t = trig(1)
    fs = cam.grab(t, timeout=2)
    assert fs.frames["color"].capture_ns >= t.requested_ns - 2e6
    assert cam.health()["stale_discarded"] - discarded == 3


def test_lost_device_frames_show_as_sequence_gaps(rig):
    dev, bus, make = rig
    cam = make()
    cam.open()
    cam.grab(trig(), timeout=2)
    dev.lose_frames = 4
    fs = cam.grab(trig(1), timeout=2)
    assert fs.extra["sequence_gaps"] == 4


def test_xlink_error_reported_at_once_and_reopened_by_device_id(rig):
    dev, bus, make = rig
    cam = make(exposure_us=5000, iso=400)
    cam.open()
    cam.grab(trig(), timeout=2)
    dev.present = False  # USB cable pulled
    t0 = time.monotonic()
    with pytest.raises(DeviceDisconnected, match="X_LINK"):
        cam.grab(trig(1), timeout=5)
    assert time.monotonic() - t0 < 1.0
    assert cam.health()["connected"] is False
    with pytest.raises(DeviceDisconnected, match="cannot open OAK 14442C10D13EABCE00"):
        cam.grab(trig(2), timeout=1)
    other = FakeOakDevice("18443010B1F3D80F00")
    bus.devices = {other.device_id: other, OURS: dev}  # another OAK is found first now
    dev.present = True
    dev.exposure_us = 8000  # it rebooted with its defaults
    fs = cam.grab(trig(3), timeout=2)
    assert bus.opened[-1] == OURS
    assert fs.extra["connection_epoch"] == 2 and cam.health()["reconnects"] == 1
    assert fs.settings["exposure_us"] == 5000  # the config's settings applied again


def test_optional_left_right_streams(rig):
    dev, bus, make = rig
    cam = make(left_right=True)
    assert cam.streams == ("color", "depth", "left", "right")
    cam.open()
    fs = cam.grab(trig(), timeout=2)
    assert fs.frames["left"].image.dtype == np.uint8 and fs.frames["left"].image.shape == (90, 160)
    assert len({f.sequence for f in fs.frames.values()}) == 1


def test_external_trigger_mode_skips_frames_of_earlier_pulses(rig):
    dev, bus, make = rig
    cam = make(trigger_mode="external")
    cam.open()
    assert cam.settings().trigger_mode == "external"
    dev.backlog = 2  # frames of two earlier FSIN edges still queued
    t = trig()
    fs = cam.grab(t, timeout=2)
    assert fs.frames["color"].capture_ns >= t.requested_ns - 2e6 and fs.settings["trigger_mode"] == "external"
