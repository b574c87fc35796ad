"""OpenCV driver: real replay of lossless footage made from Middlebury pairs; live V4L2 logic against a
fake device layer (controls, buffers, unplug/replug)."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from agent.drivers.base import CameraSettings, Trigger
from agent.drivers.opencv_camera import (
    OpenCVCamera,
    OpenCVCameraOptions,
    SideBySideStereoCamera,
    SideBySideStereoOptions,
    classify_source,
)
from agent.errors import DeviceDisconnected, DeviceError, DeviceRejected, DeviceTimeout, ProtocolError
from tests.cameras.fakes import FakeUvcBus, FakeUvcDevice


def trig(i: int = 0) -> Trigger:
    return Trigger(trigger_id=f"run:{i}", requested_ns=time.time_ns())


def middlebury_pair(shared_data, name):
    folder = shared_data / "middlebury_stereo" / name
    return cv2.imread(str(folder / "imL.png"), cv2.IMREAD_COLOR), cv2.imread(
        str(folder / "imR.png"), cv2.IMREAD_COLOR
    )


def test_sources_are_classified():
    assert classify_source(0) == "device"
    assert classify_source("/dev/v4l/by-id/usb-X-video-index0") == "device"
    assert classify_source("rtsp://10.0.0.2/stream") == "url"
    assert classify_source("/data/run/%04d.png") == "images"
    assert classify_source("/data/run/pairs.mkv") == "file"


def test_replayed_ffv1_side_by_side_video_gives_the_source_images(shared_data, tmp_path):
    left, right = middlebury_pair(shared_data, "tsukuba")  # 384x288: even, as video codecs need
    sbs = np.hstack([left, right])
    path = tmp_path / "pairs.mkv"
    writer = cv2.VideoWriter(
        str(path), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"FFV1"), 10.0, (sbs.shape[1], sbs.shape[0])
    )
    assert writer.isOpened(), "this OpenCV build cannot write FFV1"
    for _ in range(3):
        writer.write(sbs)
    writer.release()

    cam = SideBySideStereoCamera("stereo", SideBySideStereoOptions(source=str(path), baseline_mm=60))
    cam.open()
    try:
        for i in range(3):
            fs = cam.grab(trig(i), timeout=5.0)
            assert fs.trigger_id == f"run:{i}"
            assert set(fs.frames) == {"left", "right"}
            np.testing.assert_array_equal(fs.frames["left"].image, cv2.cvtColor(left, cv2.COLOR_BGR2RGB))
            np.testing.assert_array_equal(fs.frames["right"].image, cv2.cvtColor(right, cv2.COLOR_BGR2RGB))
            assert fs.frames["left"].capture_ns == fs.frames["right"].capture_ns
            assert fs.extra["baseline_mm"] == 60
        with pytest.raises(DeviceError, match="end of recording after 3 frames"):
            cam.grab(trig(3), timeout=5.0)
    finally:
        cam.close()


def test_replayed_png_sequence_keeps_odd_sized_pairs_exact(shared_data, tmp_path):
    left, right = middlebury_pair(shared_data, "teddy")  # 450x375: odd height, kept by PNG
    for i in range(2):
        assert cv2.imwrite(str(tmp_path / f"sbs_{i:04d}.png"), np.hstack([left, right]))
    cam = SideBySideStereoCamera(
        "stereo", SideBySideStereoOptions(source=str(tmp_path / "sbs_%04d.png"), loop=True)
    )
    cam.open()
    try:
        for i in range(3):  # the third grab loops back to the first file
            fs = cam.grab(trig(i), timeout=5.0)
            np.testing.assert_array_equal(fs.frames["left"].image, cv2.cvtColor(left, cv2.COLOR_BGR2RGB))
            np.testing.assert_array_equal(fs.frames["right"].image, cv2.cvtColor(right, cv2.COLOR_BGR2RGB))
        assert fs.settings["width"] == 900 and fs.settings["eye_width"] == 450
        # replayed footage has no exposure control: refused, nothing changed
        before = cam.settings()
        with pytest.raises(DeviceRejected):
            cam.configure(CameraSettings(exposure_us=300))
        assert cam.settings() == before
    finally:
        cam.close()


def test_missing_recording_is_a_clear_error(tmp_path):
    cam = OpenCVCamera("c", OpenCVCameraOptions(source=str(tmp_path / "nope.mkv")))
    with pytest.raises(DeviceError, match="does not exist"):
        cam.open()


# --- live cameras through the fake V4L2 layer -------------------------------------------------------


@pytest.fixture
def bus(tmp_path):
    return FakeUvcBus(tmp_path)


def live(bus, cls=OpenCVCamera, opts_cls=OpenCVCameraOptions, **options):
    options.setdefault("source", 0)
    return cls("cam", opts_cls(dev_dir=str(bus.dev), **options), capture_factory=bus.factory)


def test_opened_by_index_but_identified_by_its_by_id_link(bus):
    dev = FakeUvcDevice("SN1", marker=11)
    bus.plug(dev, 0)
    cam = live(bus, width=1280, height=720, exposure_us=5000, gain=4)
    cam.open()
    assert cam.hardware_id == "usb-Fake_Cam_SN1-video-index0"
    s = cam.settings()
    assert (s.width, s.height, s.exposure_us, s.gain, s.auto_exposure) == (1280, 720, 5000, 4, False)
    fs = cam.grab(trig(), timeout=2.0)
    img = fs.frames["color"].image
    assert img.shape == (720, 1280, 3) and img[0, 0, 0] == 11
    assert fs.settings["exposure_us"] == 5000 and fs.extra["hardware_id"] == cam.hardware_id
    # the capture time is the V4L2 buffer time (CLOCK_MONOTONIC) mapped to the wall clock
    assert fs.frames["color"].device_ts_ns is not None
    assert abs(fs.frames["color"].capture_ns - time.time_ns()) < 1e9


def test_settings_read_back_and_take_effect_from_the_next_frame_set(bus):
    dev = FakeUvcDevice("SN1", marker=1)
    bus.plug(dev, 0)
    cam = live(bus, exposure_us=2000)
    cam.open()
    gen = cam.grab(trig(), timeout=2.0).extra["settings_generation"]
    dev.fill_buffer(3, age_s=0.0)  # frames already queued with the old exposure
    # 333 us is not a whole number of V4L2 100 us steps: the device keeps 300 us and says so
    readback = cam.configure(CameraSettings(exposure_us=333, white_balance_k=5000))
    assert readback.exposure_us == 300 and readback.white_balance_k == 5000
    assert readback.auto_exposure is False and readback.auto_white_balance is False
    fs = cam.grab(trig(1), timeout=2.0)
    assert fs.settings["exposure_us"] == 300  # read back, not the 333 asked
    assert fs.extra["settings_adjusted"]["exposure_us"] == [333, 300]
    assert fs.extra["settings_generation"] == gen + 1
    assert (
        fs.frames["color"].image[5, 5, 0] == 3 // 2
    )  # pixels exposed with the new setting, not buffered ones
    assert cam.health()["stale_discarded"] >= 3


def test_rejected_setting_changes_nothing(bus):
    dev = FakeUvcDevice("SN1", marker=1)
    bus.plug(dev, 0)
    cam = live(bus, exposure_us=2000, gain=2)
    cam.open()
    before = cam.settings()
    with pytest.raises(DeviceRejected, match="gain"):
        cam.configure(CameraSettings(exposure_us=1000, gain=500))  # gain out of the device's range
    assert cam.settings() == before
    assert dev.props[cv2.CAP_PROP_EXPOSURE] == 20  # exposure restored on the device too
    dev.refuse.add(cv2.CAP_PROP_WB_TEMPERATURE)
    with pytest.raises(DeviceRejected, match="white_balance_k"):
        cam.configure(CameraSettings(white_balance_k=5000))
    with pytest.raises(DeviceRejected, match="frame size"):
        cam.configure(CameraSettings(width=1920, height=1080))  # not a size this camera has
    assert cam.settings().width == 640
    assert cam.health()["rejected_settings"] == 3


def test_timeout_then_recovery_counts_the_drop(bus):
    dev = FakeUvcDevice("SN1", marker=1)
    bus.plug(dev, 0)
    cam = live(bus)
    cam.open()
    dev.hang_s = 0.6
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout):
        cam.grab(trig(), timeout=0.15)
    assert time.monotonic() - t0 < 0.4  # the grab's deadline holds although the read is stuck
    fs = cam.grab(trig(1), timeout=2.0)  # collects the stuck (stale) read and takes a fresh one
    assert fs.frames["color"].capture_ns >= 0
    h = cam.health()
    assert h["timeouts"] == 1 and h["dropped"] == 1 and h["ok"]


def test_bad_frames_are_dropped_and_counted(bus):
    dev = FakeUvcDevice("SN1", marker=1)
    bus.plug(dev, 0)
    cam = live(bus)
    cam.open()
    dev.bad_frames = 2
    fs = cam.grab(trig(), timeout=2.0)
    assert fs.frames["color"].image.shape == (480, 640, 3)
    assert cam.health()["bad_frames"] == 2
    dev.bad_frames = 10_000
    with pytest.raises(ProtocolError, match="bad frames"):
        cam.grab(trig(1), timeout=0.2)


def test_vanished_camera_reported_at_once_and_reopened_by_hardware_id(bus):
    ours = FakeUvcDevice("SN1", marker=1)
    bus.plug(ours, 0)
    cam = live(bus, width=1280, height=720)
    cam.open()
    cam.grab(trig(), timeout=2.0)
    bus.unplug(ours)
    t0 = time.monotonic()
    with pytest.raises(DeviceDisconnected, match="vanished"):
        cam.grab(trig(1), timeout=5.0)
    assert time.monotonic() - t0 < 1.0  # reported at once, not after the 5 s timeout
    assert cam.health()["connected"] is False and not cam.health()["ok"]
    with pytest.raises(DeviceDisconnected, match="still gone"):
        cam.grab(trig(2), timeout=1.0)
    # another camera takes index 0; ours comes back as video3
    stranger = FakeUvcDevice("SN2", marker=2)
    bus.plug(stranger, 0)
    bus.plug(ours, 3)
    fs = cam.grab(trig(3), timeout=2.0)
    assert fs.frames["color"].image[0, 0, 0] == 1  # ours, not whatever sits at index 0
    assert bus.opens[-1].endswith("video3")
    assert fs.extra["connection_epoch"] == 2 and cam.health()["reconnects"] == 1
    # settings from the config are applied again after the reconnect
    assert fs.settings["width"] == 1280 and ours.props[cv2.CAP_PROP_FRAME_WIDTH] == 1280


def test_no_frame_from_the_old_connection_after_a_reconnect(bus):
    dev = FakeUvcDevice("SN1", marker=1)
    bus.plug(dev, 0)
    cam = live(bus)
    cam.open()
    dev.hang_s = 1.5
    with pytest.raises(DeviceTimeout):
        cam.grab(trig(), timeout=0.1)  # a read of the old connection is still stuck in the device
    bus.unplug(dev)
    bus.plug(dev, 1)
    cam.reconnect()
    reconnect_ns = time.time_ns()
    t0 = time.monotonic()
    fs = cam.grab(trig(1), timeout=2.0)
    assert time.monotonic() - t0 < 1.0  # not queued behind the stuck read
    assert fs.extra["connection_epoch"] == 2
    assert fs.frames["color"].capture_ns >= reconnect_ns - 1_000_000


def test_camera_without_stable_id_is_not_reopened_by_index(bus, tmp_path):
    dev = FakeUvcDevice("SN1", marker=1)
    bus.plug(dev, 0)
    (bus.by_id / bus.link_name(dev)).unlink()  # e.g. a camera without a serial number
    cam = live(bus)
    cam.open()
    assert cam.hardware_id is None
    bus.unplug(dev)
    with pytest.raises(DeviceDisconnected):
        cam.grab(trig(), timeout=0.5)
    bus.plug(FakeUvcDevice("SN2", marker=2), 0)  # a different camera appears at the same index
    (bus.by_id / "usb-Fake_Cam_SN2-video-index0").unlink()
    with pytest.raises(DeviceDisconnected, match="no by-id hardware id"):
        cam.grab(trig(1), timeout=0.5)


def test_live_side_by_side_camera_splits_one_trigger(bus):
    dev = FakeUvcDevice("SN9", marker=9, width=2560, height=720)
    bus.plug(dev, 0)
    cam = live(
        bus,
        SideBySideStereoCamera,
        SideBySideStereoOptions,
        source=str(bus.by_id / bus.link_name(dev)),
        width=2560,
        height=720,
        fourcc="MJPG",
    )
    cam.open()
    assert cam.hardware_id == bus.link_name(dev)
    fs = cam.grab(trig(7), timeout=2.0)
    left, right = fs.frames["left"], fs.frames["right"]
    assert left.image.shape == right.image.shape == (720, 1280, 3)
    assert left.image[0, 0, 0] == 9 and tuple(right.image[0, 0]) == (30, 20, 10)  # BGR -> RGB
    assert left.sequence == right.sequence and fs.trigger_id == "run:7"
    assert dev.props[cv2.CAP_PROP_FOURCC] == cv2.VideoWriter_fourcc(*"MJPG")


def test_broken_network_stream_is_reported_and_reopened():
    """A URL source goes through the same seam; a stream that stops is lost and reopened by URL."""
    opened = []

    class Stream:
        def __init__(self, frames):
            self.frames = frames

        def isOpened(self):
            return True

        def read(self):
            if not self.frames:
                return False, None
            self.frames -= 1
            return True, np.full((48, 64, 3), 7, np.uint8)

        def get(self, prop):
            return {cv2.CAP_PROP_FRAME_WIDTH: 64, cv2.CAP_PROP_FRAME_HEIGHT: 48, cv2.CAP_PROP_FPS: 25}.get(
                prop, -1
            )

        def set(self, prop, value):
            return False

        def release(self):
            pass

    def factory(target, api):
        opened.append((target, api))
        return Stream(frames=1)

    cam = OpenCVCamera("ipcam", OpenCVCameraOptions(source="rtsp://10.0.0.9/live"), capture_factory=factory)
    cam.open()
    assert (
        opened == [("rtsp://10.0.0.9/live", cv2.CAP_FFMPEG)] and cam.hardware_id == "url:rtsp://10.0.0.9/live"
    )
    assert cam.grab(trig(), timeout=1).frames["color"].image.shape == (48, 64, 3)
    with pytest.raises(DeviceDisconnected, match="stopped delivering"):
        cam.grab(trig(1), timeout=1)
    fs = cam.grab(trig(2), timeout=1)
    assert len(opened) == 2 and fs.extra["connection_epoch"] == 2


def test_focus_is_fixed_and_read_back(bus):
    dev = FakeUvcDevice("SN1", marker=1)
    bus.plug(dev, 0)
    cam = live(bus, focus=120)
    cam.open()
    assert dev.props[cv2.CAP_PROP_AUTOFOCUS] == 0
    assert cam.grab(trig(), timeout=2).extra["focus"] == 120
    dev2 = FakeUvcDevice("SN2", marker=2)
    bus.plug(dev2, 1)
    cam2 = live(bus, source=1, focus=400)  # beyond the lens range
    with pytest.raises(DeviceRejected, match="focus"):
        cam2.open()


def test_frame_taken_long_after_its_trigger_is_counted_late(bus):
    dev = FakeUvcDevice("SN1", marker=1)
    bus.plug(dev, 0)
    cam = live(bus)
    cam.open()
    on_time = cam.grab(trig(), timeout=2)
    assert "late_ms" not in on_time.extra and cam.health()["late"] == 0
    delayed = Trigger(trigger_id="r:1", requested_ns=time.time_ns() - 500_000_000)  # 0.5 s ago
    fs = cam.grab(delayed, timeout=2)
    assert fs.extra["late_ms"] >= 500 and cam.health()["late"] == 1
