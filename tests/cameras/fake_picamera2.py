"""A faithful fake of picamera2's Picamera2 object (the API as on Raspberry Pi OS): camera list with
libcamera ids, advertised control ranges, stills configuration, non-blocking capture_request + wait with
timeout, requests that must be released, controls applied a few frames late and quantised by the sensor
(IMX477-like line time and gain steps), metadata with SensorTimestamp on CLOCK_MONOTONIC."""

from __future__ import annotations

import threading
import time

import numpy as np

LINE_TIME_US = 14.0  # exposure is a whole number of sensor lines


class FakeSensor:
    def __init__(self, cam_id: str, model: str = "imx477", width=4056, height=3040):
        self.id = cam_id
        self.model = model
        self.full_size = (width, height)
        self.present = True
        self.hang = False
        self.bad_frames = 0
        self.frame_us = 100_000  # 10 fps stills pipeline
        self.queued_old = 0  # completed frames waiting in the buffers (exposed before now)


class FakeBoard:
    """The Pi's camera connectors."""

    sensors: list[FakeSensor] = []

    @classmethod
    def install(cls, *sensors: FakeSensor) -> type:
        cls.sensors = list(sensors)
        return FakePicamera2


class FakeJob:
    def __init__(self, request):
        self.request = request


class FakeRequest:
    def __init__(self, image, metadata, owner):
        self._image, self._metadata, self._owner = image, metadata, owner
        self.released = False

    def make_array(self, name):
        assert name == "main" and not self.released
        return self._image

    def get_metadata(self):
        return dict(self._metadata)

    def release(self):
        self.released = True
        self._owner.outstanding -= 1


class FakePicamera2:
    @staticmethod
    def global_camera_info():
        return [
            {"Model": s.model, "Location": 2, "Rotation": 0, "Id": s.id, "Num": i}
            for i, s in enumerate(s for s in FakeBoard.sensors if s.present)
        ]

    def __init__(self, camera_num=0):
        present = [s for s in FakeBoard.sensors if s.present]
        if camera_num >= len(present):
            raise IndexError("list index out of range")  # what picamera2 does for a missing camera
        self.sensor = present[camera_num]
        self.camera_controls = {
            "ExposureTime": (114, 694_434_349, None),
            "AnalogueGain": (1.0, 22.26, None),
            "AeEnable": (False, True, None),
            "AwbEnable": (False, True, None),
            "ColourGains": (0.0, 32.0, None),
            "FrameDurationLimits": (33_333, 694_434_742, None),
        }
        self.config = None
        self.started = False
        self.applied = {
            "ExposureTime": 20_000,
            "AnalogueGain": 1.0,
            "AeEnable": True,
            "AwbEnable": True,
            "ColourGains": (2.0, 1.6),
        }
        self.pending: list[list] = []
        self.control_log: list[dict] = []
        self.outstanding = 0
        self.lock = threading.Lock()

    def create_still_configuration(self, main=None, buffer_count=1, controls=None):
        main = dict(main or {})
        main.setdefault("size", self.sensor.full_size)
        main.setdefault("format", "BGR888")
        return {"use_case": "still", "main": main, "buffer_count": buffer_count, "controls": controls or {}}

    def configure(self, config):
        size = tuple(config["main"]["size"])
        aligned = (size[0] // 16 * 16, size[1])  # libcamera aligns widths of RGB888 streams
        self.config = {**config, "main": {**config["main"], "size": aligned}}

    def camera_configuration(self):
        return self.config

    def start(self):
        if not self.sensor.present:
            raise RuntimeError("Failed to start camera")
        self.started = True

    def stop(self):
        self.started = False

    def close(self):
        self.started = False

    def set_controls(self, controls):
        for key in controls:
            if key not in self.camera_controls:
                raise RuntimeError(f"Control {key} is not advertised by libcamera")
        self.control_log.append(dict(controls))
        self.pending.append([2, dict(controls)])  # libcamera: effective two frames later

    def _sensor_apply(self, controls):
        for key, value in controls.items():
            if key == "ExposureTime":
                lines = int(value // LINE_TIME_US)
                self.applied[key] = int(lines * LINE_TIME_US)
            elif key == "AnalogueGain":
                self.applied[key] = round(value * 16) / 16  # gain register steps
            else:
                self.applied[key] = value

    def _next_frame(self):
        s = self.sensor
        for p in self.pending:
            p[0] -= 1
        for p in [p for p in self.pending if p[0] <= 0]:
            self._sensor_apply(p[1])
            self.pending.remove(p)
        w, h = self.config["main"]["size"]
        level = min(255, int(self.applied["ExposureTime"] * self.applied["AnalogueGain"] / 400))
        img = np.full((h, w, 3), level, np.uint8)
        img[0, 0] = (10, 20, 30)  # B, G, R in memory, as libcamera's RGB888
        if s.bad_frames:
            s.bad_frames -= 1
            img = img[: h // 2]
        now = time.monotonic_ns()
        age = 0
        if s.queued_old:
            s.queued_old -= 1
            age = 300_000_000
        md = {
            "SensorTimestamp": now - age,
            "ExposureTime": self.applied["ExposureTime"],
            "AnalogueGain": self.applied["AnalogueGain"],
            "ColourTemperature": 4900 if self.applied["AwbEnable"] else 5600,
            "ColourGains": self.applied["ColourGains"],
            "FrameDuration": s.frame_us,
            "SensorTemperature": 41.0,
            "Lux": 400.0,
        }
        return img, md

    def capture_request(self, wait=None, signal_function=None):
        assert wait is False, "the driver must not block inside picamera2 without a timeout"
        if not self.started:
            raise RuntimeError("Camera is not running")
        if not self.sensor.present:
            raise RuntimeError("Device or resource busy: camera frontend has timed out")
        job = FakeJob(None)
        if not self.sensor.hang:
            time.sleep(0.002)
            img, md = self._next_frame()
            self.outstanding += 1
            job.request = FakeRequest(img, md, self)
        return job

    def wait(self, job, timeout=None):
        if job.request is None:
            time.sleep(timeout or 0)
            raise TimeoutError("picamera2 job timed out")
        return job.request
