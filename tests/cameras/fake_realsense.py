"""A fake ``pyrealsense2`` module: the API names the driver uses (checked against the real module in
tests/cameras/test_realsense.py), with the devices' documented behaviour:

- D405: colour comes from the stereo module, so there is no colour sensor (``first_color_sensor`` raises,
  as librealsense does for a device without one) and exposure/gain/white balance are depth-sensor options;
  exposure in us 1..165000, gain 16..248 (librealsense#6384); depth and colour share one imager, so depth is
  already pixel-aligned and ``rs.align`` changes nothing.
- D435i: a separate RGB sensor whose exposure is in 100 us units (1..10000) and snaps to its own table of
  values (600 -> 625, librealsense#5493, #8243); it offers no ``actual_exposure`` metadata (librealsense#7267);
  its depth is from another viewpoint: the raw depth image is shifted and ``rs.align`` shifts it back.
  An IMU (accel 63/250 Hz, gyro 200/400 Hz) streams through its own pipeline.
- A new manual exposure shows only some frames later (librealsense#11228: up to 5-6 frames).
- ``global_time_enabled`` = 1: timestamps are host-clock ms (``global_time``); 0: device ms since boot
  (``hardware_clock``).
- Unplugged: ``try_wait_for_frames`` returns (False, None) after its timeout, the device leaves
  ``query_devices()``, option calls raise RuntimeError; replugged, it comes back with default options.
"""

from __future__ import annotations

import enum
import time
from types import SimpleNamespace

import numpy as np

RGB_EXPOSURE_TABLE = (1, 2, 3, 5, 10, 20, 39, 78, 156, 312, 625, 1250, 2500, 5000, 10000)  # 100 us units


class stream(enum.Enum):  # noqa: N801 - the real module's names
    depth = 1
    color = 2
    accel = 5
    gyro = 6


class format(enum.Enum):  # noqa: N801,A001
    z16 = 1
    rgb8 = 5
    motion_xyz32f = 12


class option(enum.Enum):  # noqa: N801
    exposure = 3
    gain = 4
    white_balance = 8
    enable_auto_exposure = 10
    enable_auto_white_balance = 11
    global_time_enabled = 60
    depth_units = 35


class camera_info(enum.Enum):  # noqa: N801
    name = 0
    serial_number = 1
    firmware_version = 2


class timestamp_domain(enum.Enum):  # noqa: N801
    hardware_clock = 0
    system_time = 1
    global_time = 2


class frame_metadata_value(enum.Enum):  # noqa: N801
    frame_counter = 0
    sensor_timestamp = 2
    actual_exposure = 3
    gain_level = 4
    auto_exposure = 5
    white_balance = 6


class distortion(enum.Enum):  # noqa: N801
    none = 0
    brown_conrady = 4
    inverse_brown_conrady = 2


class FakeDevice:
    """One physical camera on the fake USB bus."""

    def __init__(self, serial: str, model: str = "D405", width=256, height=144, exposure_latency_frames=3):
        self.serial, self.model = serial, model
        self.width, self.height = width, height
        self.present = True
        self.exposure_latency_frames = exposure_latency_frames
        self.silent = False
        self.lose_frames = 0
        self.bad_sets = 0
        self.depth_scale = 0.0001 if model == "D405" else 0.001  # D405 ships with 0.1 mm depth units
        self.boot_ns = time.time_ns() - 3_600_000_000_000  # device clock: ms since it booted
        self.imu = model.endswith("i")
        self.intrinsics: dict[str, float] = {}  # factory calibration overrides (fx, fy, ppx, ppy)
        self.reset_options()
        self.number = 0
        self.pending: list[list] = []
        self.set_calls: list[tuple[str, float]] = []

    @property
    def rgb_sensor(self) -> bool:
        return self.model != "D405"

    def reset_options(self) -> None:
        if self.rgb_sensor:
            self.options = {"exposure": 156.0, "gain": 64.0, "white_balance": 4600.0}
        else:
            self.options = {"exposure": 33000.0, "gain": 16.0, "white_balance": 4600.0}
        self.options.update(enable_auto_exposure=1.0, enable_auto_white_balance=1.0, global_time_enabled=1.0)
        self.active_exposure = self.options["exposure"]

    def ranges(self) -> dict[str, tuple[float, float]]:
        if self.rgb_sensor:
            return {"exposure": (1, 10000), "gain": (0, 128), "white_balance": (2800, 6500)}
        return {"exposure": (1, 165000), "gain": (16, 248), "white_balance": (2800, 6500)}

    def set(self, name: str, value: float) -> None:
        lo, hi = self.ranges().get(name, (0, 1e9))
        if not lo <= value <= hi:
            raise RuntimeError(f"set_option(id={name}) failed! value {value} is out of range [{lo}, {hi}]")
        self.set_calls.append((name, value))
        if name == "exposure" and self.rgb_sensor:
            value = float(min(RGB_EXPOSURE_TABLE, key=lambda v: abs(v - value)))
        self.options[name] = float(value)
        if name == "exposure":
            self.pending.append([self.exposure_latency_frames, float(value)])

    def tick(self) -> None:
        for p in self.pending:
            p[0] -= 1
        for p in [p for p in self.pending if p[0] <= 0]:
            self.active_exposure = p[1]
            self.pending.remove(p)
        self.number += 1 + self.lose_frames
        self.lose_frames = 0


class FakeBus:
    def __init__(self, *devices: FakeDevice):
        self.devices = list(devices)

    def present(self) -> list[FakeDevice]:
        return [d for d in self.devices if d.present]

    def module(self) -> FakeRealsense:
        return FakeRealsense(self)


class _Info:
    def __init__(self, dev: FakeDevice):
        self.dev = dev

    def get_info(self, what):
        return {
            camera_info.name: f"Intel RealSense {self.dev.model.upper()}",
            camera_info.serial_number: self.dev.serial,
            camera_info.firmware_version: "5.16.0.1",
        }[what]


class _Sensor:
    def __init__(self, dev: FakeDevice, kind: str):
        self.dev, self.kind = dev, kind

    def _alive(self):
        if not self.dev.present:
            raise RuntimeError("No such device")

    def is_motion_sensor(self) -> bool:
        return self.kind == "motion"

    def supports(self, opt) -> bool:
        owns_colour = self.kind == ("color" if self.dev.rgb_sensor else "depth")
        return opt == option.global_time_enabled or (owns_colour and opt.name in self.dev.options)

    def set_option(self, opt, value: float) -> None:
        self._alive()
        if not self.supports(opt):
            raise RuntimeError(f"object doesn't support option #{opt.value}")
        self.dev.set(opt.name, float(value))

    def get_option(self, opt) -> float:
        self._alive()
        if not self.supports(opt):
            raise RuntimeError(f"object doesn't support option #{opt.value}")
        return self.dev.options[opt.name]

    def get_depth_scale(self) -> float:
        return self.dev.depth_scale


class _DeviceHandle(_Info):
    def query_sensors(self):
        kinds = ["depth"] + (["color"] if self.dev.rgb_sensor else []) + (["motion"] if self.dev.imu else [])
        return [_Sensor(self.dev, k) for k in kinds]

    def first_depth_sensor(self):
        return _Sensor(self.dev, "depth")

    def first_color_sensor(self):
        if not self.dev.rgb_sensor:
            raise RuntimeError("No color sensor in this device")  # what librealsense says for a D405
        return _Sensor(self.dev, "color")


class _Intrinsics(SimpleNamespace):
    pass


class _StreamProfile:
    def __init__(self, dev: FakeDevice, kind):
        self.dev, self.kind = dev, kind

    def as_video_stream_profile(self):
        return self

    def stream_type(self):
        return self.kind

    def get_intrinsics(self):
        w, h = self.dev.width, self.dev.height
        k = {"fx": 0.51 * w, "fy": 0.509 * w, "ppx": w / 2 + 1.5, "ppy": h / 2 - 0.7, **self.dev.intrinsics}
        return _Intrinsics(
            width=w, height=h, model=distortion.inverse_brown_conrady, coeffs=[0.0, 0.0, 0.0, 0.0, 0.0], **k
        )


class _Profile:
    def __init__(self, dev: FakeDevice):
        self.dev = dev

    def get_device(self):
        return _DeviceHandle(self.dev)

    def get_stream(self, kind):
        return _StreamProfile(self.dev, kind)


class _Frame:
    def __init__(self, dev, kind, data, ts_ms, domain, number, md):
        self.dev, self.kind, self.data = dev, kind, data
        self.ts_ms, self.domain, self.number, self.md = ts_ms, domain, number, md

    def __bool__(self):
        return True

    def get_data(self):
        return self.data

    def get_timestamp(self):
        return self.ts_ms

    def get_frame_timestamp_domain(self):
        return self.domain

    def get_frame_number(self):
        return self.number

    def supports_frame_metadata(self, what) -> bool:
        return what in self.md

    def get_frame_metadata(self, what):
        if what not in self.md:
            raise RuntimeError(f"metadata {what.name} is not available")
        return self.md[what]

    def as_motion_frame(self):
        return self

    def get_motion_data(self):
        return SimpleNamespace(x=self.data[0], y=self.data[1], z=self.data[2])

    def get_profile(self):
        return _StreamProfile(self.dev, self.kind)


class _FrameSet:
    def __init__(self, frames: dict, aligned: bool):
        self.frames, self.aligned = frames, aligned

    def get_color_frame(self):
        return self.frames.get(stream.color)

    def get_depth_frame(self):
        return self.frames.get(stream.depth)

    def __iter__(self):
        return iter(self.frames.values())


DEPTH_SHIFT_PX = 6  # D435: the depth imager sits beside the RGB sensor


class FakeRealsense:
    """Stands in for the ``pyrealsense2`` module (one per fake USB bus)."""

    stream, format, option, camera_info = stream, format, option, camera_info
    timestamp_domain, frame_metadata_value, distortion = timestamp_domain, frame_metadata_value, distortion

    def __init__(self, bus: FakeBus):
        self.bus = bus
        fake = self

        class context:  # noqa: N801
            def query_devices(self):
                return [_DeviceHandle(d) for d in fake.bus.present()]

        class config:  # noqa: N801
            def __init__(self):
                self.serial, self.streams = None, {}

            def enable_device(self, serial):
                self.serial = serial

            def enable_stream(self, kind, *args):
                self.streams[kind] = args

        class pipeline:  # noqa: N801
            def __init__(self):
                self.dev, self.cfg = None, None

            def start(self, cfg):
                devs = [d for d in fake.bus.present() if d.serial == cfg.serial]
                if not devs:
                    raise RuntimeError("No device connected")
                dev = devs[0]
                if {stream.accel, stream.gyro} & set(cfg.streams) and not dev.imu:
                    raise RuntimeError("Couldn't resolve requests")
                self.dev, self.cfg = dev, cfg
                self.last_imu_ms = time.time_ns() / 1e6
                return _Profile(dev)

            def stop(self):
                if self.dev is None:
                    raise RuntimeError("stop() cannot be called before start()")
                self.dev = None

            def try_wait_for_frames(self, timeout_ms=5000):
                dev = self.dev
                if stream.accel in self.cfg.streams:
                    return fake._imu_frames(self, dev)
                if dev is None or not dev.present or dev.silent:
                    time.sleep(timeout_ms / 1000)
                    return False, None
                time.sleep(0.002)
                dev.tick()
                return True, fake._video_frames(dev)

        class align:  # noqa: N801
            def __init__(self, to):
                self.to = to

            def process(self, frames: _FrameSet):
                out = dict(frames.frames)
                depth = out.get(stream.depth)
                if depth is not None and frames.aligned is False:
                    moved = np.zeros_like(depth.data)
                    moved[:, :-DEPTH_SHIFT_PX] = depth.data[:, DEPTH_SHIFT_PX:]
                    out[stream.depth] = _Frame(
                        depth.dev, depth.kind, moved, depth.ts_ms, depth.domain, depth.number, depth.md
                    )
                return _FrameSet(out, True)

        self.context, self.config, self.pipeline, self.align = context, config, pipeline, align

    @staticmethod
    def _clock(dev: FakeDevice) -> tuple[float, timestamp_domain]:
        now = time.time_ns()
        if dev.options["global_time_enabled"]:
            return now / 1e6, timestamp_domain.global_time
        return (now - dev.boot_ns) / 1e6, timestamp_domain.hardware_clock

    def _video_frames(self, dev: FakeDevice) -> _FrameSet:
        ts, domain = self._clock(dev)
        h, w = dev.height, dev.width
        level = min(255, int(dev.active_exposure * (100 if dev.rgb_sensor else 1) // 100))
        rgb = np.full((h, w, 3), level, np.uint8)
        rgb[0, 0] = (1, 2, 3)
        depth_units = round(0.5 / dev.depth_scale)  # a flat belt 0.5 m below
        depth = np.full((h, w), depth_units, np.uint16)
        depth[:, w // 2 :] = round(depth_units * 0.9)  # a step: the aligned image must keep it at w/2
        if dev.rgb_sensor:
            raw = np.zeros_like(depth)
            raw[:, DEPTH_SHIFT_PX:] = depth[:, :-DEPTH_SHIFT_PX]
            depth = raw
        if dev.bad_sets > 0:
            dev.bad_sets -= 1
            depth = depth[: h // 2]
        md = {
            frame_metadata_value.gain_level: dev.options["gain"],
            frame_metadata_value.sensor_timestamp: int(ts * 1000),
        }
        md[frame_metadata_value.auto_exposure] = dev.options["enable_auto_exposure"]
        if not dev.rgb_sensor:
            md[frame_metadata_value.actual_exposure] = dev.active_exposure
        md[frame_metadata_value.white_balance] = dev.options["white_balance"]
        frames = {
            stream.color: _Frame(dev, stream.color, rgb, ts, domain, dev.number, md),
            stream.depth: _Frame(dev, stream.depth, depth, ts, domain, dev.number, md),
        }
        return _FrameSet(frames, aligned=not dev.rgb_sensor)

    def _imu_frames(self, pipe, dev: FakeDevice):
        if dev is None or not dev.present:
            raise RuntimeError("No such device")
        now_ms = time.time_ns() / 1e6
        if now_ms - pipe.last_imu_ms < 4:
            return False, None
        frames = {}
        ts, domain = self._clock(dev)
        frames[stream.accel] = _Frame(dev, stream.accel, (0.0, -9.81, 0.05), ts, domain, 0, {})
        frames[stream.gyro] = _Frame(dev, stream.gyro, (0.001, 0.0, -0.002), ts, domain, 0, {})
        pipe.last_imu_ms = now_ms
        return True, _FrameSet(frames, True)
