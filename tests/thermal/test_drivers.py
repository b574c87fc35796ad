"""Thermal camera drivers through their real code, only the device layer faked (fake VideoCapture, a
folder written by a fake vendor tool)."""

from __future__ import annotations

import shutil
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from agent.drivers.base import CameraSettings, Trigger
from agent.drivers.registry import driver_class
from agent.drivers.thermal import (
    FlirJpegThermalCamera,
    FolderThermalCamera,
    Y16ThermalCamera,
    false_colour,
)
from agent.errors import DeviceDisconnected, DeviceRejected, DeviceTimeout, ProtocolError


def _trigger(n: int = 1) -> Trigger:
    return Trigger(trigger_id=f"t{n}", requested_ns=time.time_ns())


def _scene_c(h: int = 120, w: int = 160) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w]
    return (20.0 + 10.0 * x / w + 5.0 * y / h).astype(np.float32)


class FakeY16Capture:
    """Behaves like cv2.VideoCapture on a PureThermal board: Y16 frames of centi-kelvin."""

    def __init__(self, frames, props=None):
        self.frames = list(frames)
        self.opened = True
        self.props = {
            cv2.CAP_PROP_FRAME_WIDTH: 160,
            cv2.CAP_PROP_FRAME_HEIGHT: 120,
            cv2.CAP_PROP_FPS: 9.0,
            cv2.CAP_PROP_CONVERT_RGB: 1.0,
            **(props or {}),
        }
        self.refuse_convert_off = False
        self.vanish_after: int | None = None
        self.reads = 0

    def isOpened(self):
        return self.opened

    def set(self, prop, value):
        if prop == cv2.CAP_PROP_CONVERT_RGB and self.refuse_convert_off:
            return False
        self.props[prop] = float(value)
        return True

    def get(self, prop):
        return self.props.get(prop, 0.0)

    def grab(self):
        return False  # nothing buffered

    def read(self):
        self.reads += 1
        if self.vanish_after is not None and self.reads > self.vanish_after:
            self.opened = False
            return False, None
        if not self.frames:
            return False, None
        return True, self.frames.pop(0)

    def release(self):
        self.opened = False


class Factory:
    def __init__(self, *captures):
        self.captures = list(captures)
        self.calls = []

    def __call__(self, source, api):
        self.calls.append(source)
        return self.captures.pop(0) if self.captures else None


def _y16(name="lepton", factory=None, **opts):
    options = Y16ThermalCamera.Options(
        source=opts.pop("source", "/dev/v4l/by-id/usb-GroupGets_PureThermal-video-index0"), **opts
    )
    return Y16ThermalCamera(name, options, None, capture_factory=factory)


def test_registry_and_options_validation():
    assert driver_class("thermal.y16") is Y16ThermalCamera
    assert driver_class("thermal.folder") is FolderThermalCamera
    assert driver_class("thermal.flir_jpeg") is FlirJpegThermalCamera
    with pytest.raises(ValueError):
        Y16ThermalCamera.Options(source=0, colour="yes")
    with pytest.raises(ValueError):
        FlirJpegThermalCamera.Options(folder="/tmp", emissivity=1.5)


def test_y16_centikelvin_frames_become_degc_with_preview():
    truth = _scene_c()
    counts = np.round((truth + 273.15) * 100).astype(np.uint16)
    cap = FakeY16Capture([counts, counts.view(np.uint8).reshape(1, -1)])  # uint16 frame, then a raw buffer
    cam = _y16(factory=Factory(cap))
    cam.open()
    assert cap.props[cv2.CAP_PROP_CONVERT_RGB] == 0.0
    assert cap.props[cv2.CAP_PROP_FOURCC] == cv2.VideoWriter_fourcc(*"Y16 ")
    for n in (1, 2):
        fs = cam.grab(_trigger(n), timeout=1.0)
        temp = fs.frames["thermal"].image
        assert temp.dtype == np.float32 and temp.shape == (120, 160)
        assert float(np.max(np.abs(temp - truth))) <= 0.0051
        preview = fs.frames["preview"].image
        assert preview.dtype == np.uint8 and preview.shape == (120, 160, 3)
        assert fs.trigger_id == f"t{n}" and fs.frames["thermal"].extra["units"] == "degC"
    assert cam.settings().width == 160 and cam.settings().height == 120
    assert cam.hardware_id.endswith("PureThermal-video-index0")


def test_y16_telemetry_rows_are_cropped():
    truth = _scene_c()
    counts = np.round((truth + 273.15) * 100).astype(np.uint16)
    with_telemetry = np.vstack([counts, np.full((2, 160), 7, np.uint16)])  # telemetry is not temperature
    cap = FakeY16Capture([with_telemetry], {cv2.CAP_PROP_FRAME_HEIGHT: 122})
    cam = _y16(factory=Factory(cap), telemetry_rows=2)
    cam.open()
    fs = cam.grab(_trigger(), timeout=1.0)
    assert fs.frames["thermal"].image.shape == (120, 160)
    assert float(fs.frames["thermal"].image.min()) > 19.0


def test_y16_bad_frames_timeouts_and_rejected_settings():
    colour = np.zeros((120, 160, 3), np.uint8)
    garbage = np.full((120, 160), 65000, np.uint16)  # 376 degC... in kelvin*100 = 650 K -> 376 C: plausible
    garbage[0, 0] = 1  # -273 degC: not a temperature
    zero = np.zeros((120, 160), np.uint16)
    cap = FakeY16Capture([colour, garbage, zero])
    cam = _y16(factory=Factory(cap))
    cam.open()
    with pytest.raises(ProtocolError, match="RGB conversion"):
        cam.grab(_trigger(1), timeout=0.5)
    with pytest.raises(ProtocolError, match="wrong units"):
        cam.grab(_trigger(2), timeout=0.5)
    with pytest.raises(ProtocolError, match="all-zero"):
        cam.grab(_trigger(3), timeout=0.5)
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout):
        cam.grab(_trigger(4), timeout=0.2)  # no frames left
    assert time.monotonic() - t0 < 1.0
    health = cam.health()
    assert health["bad_frames"] == 3 and health["timeouts"] == 1 and health["dropped"] == 4
    with pytest.raises(DeviceRejected):
        cam.configure(CameraSettings(exposure_us=1000))
    assert health["connected"]


def test_y16_refuses_backend_that_keeps_rgb_conversion():
    cap = FakeY16Capture([])
    cap.refuse_convert_off = True
    cam = _y16(factory=Factory(cap))
    with pytest.raises(DeviceRejected, match="RGB conversion"):
        cam.open()


def test_y16_vanishes_and_is_reopened_by_hardware_id():
    counts = np.round((_scene_c() + 273.15) * 100).astype(np.uint16)
    first = FakeY16Capture([counts])
    first.vanish_after = 1
    second = FakeY16Capture([counts])
    factory = Factory(first, second)
    cam = _y16(factory=factory, source=0, hardware_id="/dev/v4l/by-id/usb-lepton-serial-42")
    cam.open()
    cam.grab(_trigger(1), timeout=0.5)
    with pytest.raises(DeviceDisconnected):
        cam.grab(_trigger(2), timeout=0.5)
    assert cam.health()["connected"] is False
    fs = cam.grab(_trigger(3), timeout=0.5)  # reopened before this grab
    assert fs.extra["connection_epoch"] == 2
    assert factory.calls == ["/dev/v4l/by-id/usb-lepton-serial-42"] * 2  # never "whatever is at index 0"


# ------------------------------------------------------------------------------------------ folder


def _write_later(path: Path, data: str | bytes, delay: float, chunks: int = 1) -> threading.Thread:
    def run():
        time.sleep(delay)
        payload = data.encode() if isinstance(data, str) else data
        step = max(1, len(payload) // chunks)
        with open(path, "wb") as handle:
            for i in range(0, len(payload), step):
                handle.write(payload[i : i + step])
                handle.flush()
                time.sleep(0.05)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def _matrix_text(temp: np.ndarray, sep: str = "\t", decimal: str = ".") -> str:
    return "\n".join(sep.join(f"{v:.2f}".replace(".", decimal) for v in row) for row in temp) + "\n"


def _folder_cam(tmp_path: Path, **opts) -> FolderThermalCamera:
    options = FolderThermalCamera.Options(folder=str(tmp_path), settle_s=0.1, **opts)
    return FolderThermalCamera("gantry_ir", options, None)


def test_folder_pairs_the_new_file_with_its_trigger(tmp_path):
    truth = _scene_c(48, 64)
    (tmp_path / "old_session.txt").write_text(_matrix_text(truth + 50))  # there before open: ignored
    cam = _folder_cam(tmp_path, width=64, height=48)
    cam.open()
    writer = _write_later(tmp_path / "cap_0001.txt", _matrix_text(truth), delay=0.15, chunks=4)
    fs = cam.grab(_trigger(1), timeout=3.0)
    writer.join()
    np.testing.assert_allclose(fs.frames["thermal"].image, truth, atol=0.006)
    assert fs.extra["source_file"] == "cap_0001.txt" and fs.trigger_id == "t1"


def test_folder_discards_files_that_predate_the_trigger(tmp_path):
    truth = _scene_c(48, 64)
    cam = _folder_cam(tmp_path)
    cam.open()
    (tmp_path / "stray.txt").write_text(_matrix_text(truth + 1))  # written between triggers
    with pytest.raises(DeviceTimeout, match="no complete capture file"):
        cam.grab(_trigger(1), timeout=0.4)
    assert cam.health()["stale_discarded"] == 1
    writer = _write_later(tmp_path / "cap.txt", _matrix_text(truth), delay=0.05)
    fs = cam.grab(_trigger(2), timeout=3.0)
    writer.join()
    assert fs.extra["source_file"] == "cap.txt"


def test_folder_trigger_command_european_csv_and_kelvin(tmp_path):
    truth = _scene_c(20, 30)
    source = tmp_path / "src.csv"
    source.write_text(_matrix_text(truth + 273.15, sep=";", decimal=","))
    watch = tmp_path / "watch"
    watch.mkdir()
    script = (
        f"import shutil,sys; shutil.copy({str(source)!r}, {str(watch)!r} + '/ir_' + sys.argv[1] + '.csv')"
    )
    cam = FolderThermalCamera(
        "vendor",
        FolderThermalCamera.Options(
            folder=str(watch),
            pattern="*.csv",
            units="k",
            settle_s=0.05,
            trigger_command=[sys.executable, "-c", script, "{trigger_id}"],
        ),
        None,
    )
    cam.open()
    fs = cam.grab(_trigger(7), timeout=5.0)
    assert fs.extra["source_file"] == "ir_t7.csv"
    np.testing.assert_allclose(fs.frames["thermal"].image, truth, atol=0.006)
    failing = FolderThermalCamera(
        "vendor2",
        FolderThermalCamera.Options(
            folder=str(watch), trigger_command=[sys.executable, "-c", "import sys; sys.exit(3)"]
        ),
        None,
    )
    failing.open()
    with pytest.raises(DeviceRejected, match="exited 3"):
        failing.grab(_trigger(8), timeout=2.0)


def test_folder_bad_files_and_missing_folder(tmp_path):
    cam = _folder_cam(tmp_path, width=64, height=48)
    cam.open()
    (tmp_path / "wrong_size.txt").write_text(_matrix_text(_scene_c(10, 10)))
    writer = _write_later(tmp_path / "wrong_size2.txt", _matrix_text(_scene_c(10, 10)), delay=0.05)
    with pytest.raises(ProtocolError, match="expected 64x48"):
        cam.grab(_trigger(1), timeout=2.0)
    writer.join()
    writer = _write_later(tmp_path / "junk.txt", "hello world\nnot numbers\n", delay=0.05)
    with pytest.raises(ProtocolError, match="unreadable"):
        cam.grab(_trigger(2), timeout=2.0)
    writer.join()
    assert cam.health()["bad_frames"] == 2
    gone = FolderThermalCamera("gone", FolderThermalCamera.Options(folder=str(tmp_path / "nope")), None)
    with pytest.raises(DeviceDisconnected, match="does not exist"):
        gone.open()


# -------------------------------------------------------------------------------------- FLIR folder


def test_flir_folder_camera_decodes_with_session_parameters(tmp_path, shared_data):
    leaf_dir = shared_data / "flir_thermal_leaves" / "example_use_case" / "measurements_leaves_fixed_param"
    reference = np.loadtxt(leaf_dir / "text" / "IR_8234.txt", delimiter="\t")
    cam = FlirJpegThermalCamera(
        "e40",
        FlirJpegThermalCamera.Options(
            folder=str(tmp_path),
            settle_s=0.05,
            emissivity=0.95,
            object_distance_m=4,
            atmospheric_temp_c=30.8,
            relative_humidity=45,
            reflected_temp_c=32,
        ),
        None,
    )
    cam.open()
    copier = threading.Thread(
        target=lambda: (time.sleep(0.1), shutil.copy(leaf_dir / "IR_8234.jpg", tmp_path))
    )
    copier.start()
    fs = cam.grab(_trigger(1), timeout=3.0)
    copier.join()
    temp = fs.frames["thermal"].image
    assert float(np.mean(np.abs(temp - reference))) < 0.005
    assert fs.frames["thermal"].extra["flir_params"]["relative_humidity"] == pytest.approx(0.45)
    # a new session parameter takes effect from the next capture
    cam.set_object_parameters(emissivity=0.90)
    copier = threading.Thread(
        target=lambda: (time.sleep(0.1), shutil.copy(leaf_dir / "IR_8236.jpg", tmp_path))
    )
    copier.start()
    fs2 = cam.grab(_trigger(2), timeout=3.0)
    copier.join()
    assert fs2.frames["thermal"].extra["flir_overrides"]["emissivity"] == 0.90
    ok, plain = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))
    _write_later(tmp_path / "phone_snapshot.jpg", plain.tobytes(), delay=0.05)
    with pytest.raises(ProtocolError, match="no FLIR radiometric data"):
        cam.grab(_trigger(3), timeout=2.0)


def test_false_colour_fixed_span():
    temp = np.array([[10.0, 20.0], [30.0, np.nan]], np.float32)
    rgb = false_colour(temp, (10.0, 30.0))
    assert rgb.shape == (2, 2, 3) and rgb.dtype == np.uint8
    assert rgb[0, 0].sum() < rgb[1, 0].sum()  # inferno: cold is dark, hot is bright


def test_folder_reads_the_irimage_text_matrices(tmp_path, shared_data):
    """The gantry rig's kind of vendor output: one tab-separated degC matrix per capture."""
    source = (
        shared_data / "flir_thermal_leaves" / "example_use_case" / "measurements_leaves_fixed_param" / "text"
    )
    cam = _folder_cam(tmp_path, width=160, height=120)
    cam.open()
    copier = threading.Thread(target=lambda: (time.sleep(0.1), shutil.copy(source / "IR_8240.txt", tmp_path)))
    copier.start()
    fs = cam.grab(_trigger(1), timeout=3.0)
    copier.join()
    np.testing.assert_allclose(
        fs.frames["thermal"].image, np.loadtxt(source / "IR_8240.txt", delimiter="\t"), atol=1e-4
    )
