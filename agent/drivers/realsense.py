"""Intel RealSense D405 / D435 / D435i (librealsense 2 via pyrealsense2): colour + depth aligned to colour.

The pyrealsense2 calls live in one thin class, ``RealsenseLink`` (the seam): it finds the camera by serial
number, starts a pipeline with colour and depth (plus a second pipeline for the D435i's IMU: motion frames
do not sync with video, so librealsense delivers them apart), aligns depth to colour with ``rs.align``,
and reads the depth scale, the colour intrinsics and the per-frame metadata. ``RealsenseCamera`` above it
does everything else: settings and their read-back, deadlines, validation, hardware timestamps mapped to
the host clock, sequence gaps and reopening by serial after a disconnect. Tests run the real
``RealsenseLink`` against a fake ``pyrealsense2`` module (``tests/cameras/fake_realsense.py``).

Device facts the code relies on (librealsense docs and maintainers' answers):

- D405 has no separate RGB sensor: its colour comes from the stereo module, so exposure, gain and white
  balance are options of ``first_depth_sensor()``; exposure there is in microseconds (1..165000,
  librealsense#6384). D435's RGB sensor (``first_color_sensor()``) takes exposure in 100 us units
  (1..10000) and snaps to its own list of values (librealsense#8243, #5493).
- A new manual exposure can take up to 5-6 frames to show (librealsense#11228): the read-back is taken
  from the frame metadata (``actual_exposure``, ``gain_level``) of frames after the change.
- ``global_time_enabled`` makes frame timestamps host-clock milliseconds (domain ``global_time``);
  otherwise they are in the device's ``hardware_clock`` and are mapped here by a tracked offset.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import structlog
from pydantic import BaseModel, ConfigDict, Field

from agent.drivers.base import CameraSettings, Deadline, Frame, FrameSet, Trigger
from agent.drivers.camera_common import CameraBase, next_good, settings_differ
from agent.errors import DeviceDisconnected, DeviceRejected, DeviceUnavailable

log = structlog.get_logger("phenorig.realsense")

# option ranges of the sensor that makes the colour image (device units; see the module docstring)
STEREO_EXPOSURE_US = (1.0, 165_000.0)
STEREO_GAIN = (16.0, 248.0)
RGB_EXPOSURE_100US = (1.0, 10_000.0)
RGB_GAIN = (0.0, 128.0)
WB_RANGE_K = (2800.0, 6500.0)


def _rs():
    try:
        import pyrealsense2 as rs
    except ImportError as exc:  # an agent without librealsense still loads every other driver
        raise DeviceUnavailable(
            "realsense",
            "pyrealsense2 is not installed (pip install pyrealsense2>=2.55; no wheel for every "
            "platform: on arm64 build librealsense with its Python bindings)",
        ) from exc
    return rs


class RealsenseOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
    serial: str | None = Field(
        default=None,
        pattern=r"^[0-9A-Za-z]{6,20}$",
        description="serial number; None = first found, then locked",
    )
    width: int = Field(default=1280, ge=256, le=1920)
    height: int = Field(default=720, ge=144, le=1080)
    fps: int = Field(default=30, ge=5, le=90)
    exposure_us: float | None = Field(default=5000.0, ge=1, le=165_000)
    gain: float | None = Field(default=16.0, ge=0, le=248, description="device units of the colour sensor")
    white_balance_k: float | None = Field(default=None, ge=2800, le=6500)
    auto_exposure: bool = False
    global_time: bool = Field(default=True, description="timestamps on the host clock (librealsense)")
    imu: bool = Field(default=False, description="D435i/D455i: accelerometer + gyro with every frame set")
    accel_hz: Literal[63, 100, 200, 250] = 250
    gyro_hz: Literal[200, 400] = 200
    settle_frames: int = Field(default=8, ge=1, le=60, description="frames a new exposure may take to show")
    settings_tolerance: float = Field(default=0.03, ge=0, le=1)
    hardware_id: str | None = None


@dataclass
class RealsenseInfo:
    serial: str
    name: str
    firmware: str
    depth_scale_m: float
    intrinsics: dict[str, Any]
    colour_from_stereo: bool  # D405: colour and its controls live on the depth sensor
    imu: bool = False
    extra: dict[str, Any] = field(default_factory=dict)


class RealsenseLinkLost(Exception):
    """The USB link failed: device gone, pipeline stopped, or librealsense raised on a dead device."""


class RealsenseLink:
    """pyrealsense2 behind one seam. ``rs`` is the module (the real one, or a fake in tests)."""

    def __init__(self, rs: Any = None):
        self.rs = rs if rs is not None else _rs()
        self.pipeline = None
        self.imu_pipeline = None
        self.align = None
        self.control = None  # the sensor whose options shape the colour image
        self.serial: str | None = None

    # --- open / close
    def find(self, serial: str | None) -> Any:
        """The device with this serial (the first one if None); raises RealsenseLinkLost."""
        rs = self.rs
        devices = list(rs.context().query_devices())
        for dev in devices:
            if serial is None or dev.get_info(rs.camera_info.serial_number) == serial:
                return dev
        seen = [d.get_info(rs.camera_info.serial_number) for d in devices]
        raise RealsenseLinkLost(f"no RealSense with serial {serial or '(any)'} is connected (found {seen})")

    def open(self, serial: str | None, o: RealsenseOptions) -> RealsenseInfo:
        rs = self.rs
        try:
            dev = self.find(serial)
            self.serial = dev.get_info(rs.camera_info.serial_number)
            name = dev.get_info(rs.camera_info.name)
            has_imu = any(s.is_motion_sensor() for s in dev.query_sensors())
            if o.imu and not has_imu:
                raise RealsenseLinkLost(f"{name} has no IMU; set imu = false")
            cfg = rs.config()
            cfg.enable_device(self.serial)
            cfg.enable_stream(rs.stream.depth, o.width, o.height, rs.format.z16, o.fps)
            cfg.enable_stream(rs.stream.color, o.width, o.height, rs.format.rgb8, o.fps)
            self.pipeline = rs.pipeline()
            profile = self.pipeline.start(cfg)
            device = profile.get_device()
            depth_sensor = device.first_depth_sensor()
            stereo_colour = "D405" in name
            self.control = depth_sensor if stereo_colour else device.first_color_sensor()
            for sensor in {id(s): s for s in (depth_sensor, self.control)}.values():
                if sensor.supports(rs.option.global_time_enabled):
                    sensor.set_option(rs.option.global_time_enabled, 1.0 if o.global_time else 0.0)
            self.align = rs.align(rs.stream.color)
            k = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
            intrinsics = {
                "width": k.width,
                "height": k.height,
                "fx": k.fx,
                "fy": k.fy,
                "cx": k.ppx,
                "cy": k.ppy,
                "distortion_model": str(k.model).split(".")[-1],
                "distortion": list(k.coeffs),
            }
            if o.imu:
                self._start_imu(o)
            return RealsenseInfo(
                serial=self.serial,
                name=name,
                firmware=dev.get_info(rs.camera_info.firmware_version),
                depth_scale_m=float(depth_sensor.get_depth_scale()),
                intrinsics=intrinsics,
                colour_from_stereo=stereo_colour,
                imu=bool(o.imu),
            )
        except RuntimeError as exc:  # librealsense raises RuntimeError for every device-side failure
            self.close()
            raise RealsenseLinkLost(str(exc)) from exc
        except RealsenseLinkLost:
            self.close()
            raise

    def _start_imu(self, o: RealsenseOptions) -> None:
        rs = self.rs
        cfg = rs.config()
        cfg.enable_device(self.serial)
        cfg.enable_stream(rs.stream.accel, rs.format.motion_xyz32f, o.accel_hz)
        cfg.enable_stream(rs.stream.gyro, rs.format.motion_xyz32f, o.gyro_hz)
        self.imu_pipeline = rs.pipeline()
        self.imu_pipeline.start(cfg)

    def close(self) -> None:
        for pipe in (self.imu_pipeline, self.pipeline):
            if pipe is not None:
                try:
                    pipe.stop()
                except RuntimeError as exc:  # stopping a pipeline of an unplugged camera raises
                    log.warning("RealSense pipeline stop failed", serial=self.serial, error=str(exc))
        self.pipeline = self.imu_pipeline = self.align = self.control = None

    # --- frames
    def _connected(self) -> bool:
        try:
            self.find(self.serial)
            return True
        except (RealsenseLinkLost, RuntimeError):
            return False

    def next_frames(self, timeout_s: float) -> dict[str, Any] | None:
        """Aligned colour + depth with their metadata; None on timeout; raises RealsenseLinkLost."""
        if self.pipeline is None:
            raise RealsenseLinkLost("pipeline is not running")
        try:
            ok, frames = self.pipeline.try_wait_for_frames(max(1, int(timeout_s * 1000)))
        except RuntimeError as exc:
            raise RealsenseLinkLost(str(exc)) from exc
        if not ok:
            if not self._connected():  # silence from an unplugged camera is a loss, not a timeout
                raise RealsenseLinkLost(f"RealSense {self.serial} is no longer on the USB bus")
            return None
        aligned = self.align.process(frames)
        color, depth = aligned.get_color_frame(), aligned.get_depth_frame()
        if not color or not depth:
            return {"problem": "frame set lacks colour or depth"}
        return {"color": self._video(color), "depth": self._video(depth), "metadata": self._metadata(color)}

    def _video(self, frame: Any) -> dict[str, Any]:
        rs = self.rs
        return {
            "image": np.asanyarray(frame.get_data()),
            "timestamp_ms": float(frame.get_timestamp()),
            "domain": str(frame.get_frame_timestamp_domain()).split(".")[-1],
            "number": int(frame.get_frame_number()),
            "sensor_ts_us": (
                int(frame.get_frame_metadata(rs.frame_metadata_value.sensor_timestamp))
                if frame.supports_frame_metadata(rs.frame_metadata_value.sensor_timestamp)
                else None
            ),
        }

    def _metadata(self, frame: Any) -> dict[str, float]:
        md = self.rs.frame_metadata_value
        out = {}
        for key, value in (
            ("actual_exposure", md.actual_exposure),
            ("gain_level", md.gain_level),
            ("white_balance", md.white_balance),
            ("auto_exposure", md.auto_exposure),
        ):
            if frame.supports_frame_metadata(value):
                out[key] = float(frame.get_frame_metadata(value))
        return out

    def imu_samples(self) -> list[dict[str, Any]]:
        """Motion samples since the last call (never blocks)."""
        if self.imu_pipeline is None:
            return []
        out = []
        try:
            while True:
                ok, frames = self.imu_pipeline.try_wait_for_frames(0)
                if not ok:
                    return out
                for f in frames:
                    m = f.as_motion_frame()
                    d = m.get_motion_data()
                    kind = str(m.get_profile().stream_type()).split(".")[-1]
                    out.append({"kind": kind, "t_ms": float(m.get_timestamp()), "xyz": [d.x, d.y, d.z]})
        except RuntimeError as exc:
            raise RealsenseLinkLost(str(exc)) from exc

    # --- options
    def set_option(self, name: str, value: float) -> None:
        try:
            self.control.set_option(getattr(self.rs.option, name), float(value))
        except RuntimeError as exc:
            raise RealsenseLinkLost(str(exc)) from exc

    def get_option(self, name: str) -> float:
        try:
            return float(self.control.get_option(getattr(self.rs.option, name)))
        except RuntimeError as exc:
            raise RealsenseLinkLost(str(exc)) from exc


class HostClock:
    """Device timestamps (ms) to host wall-clock ns. ``global_time``/``system_time`` are host ms already;
    ``hardware_clock`` gets an offset: the smallest (arrival - device time) seen, since transfer only
    ever delays a frame (the lower envelope tracks the true offset)."""

    def __init__(self):
        self.offset_ms: float | None = None

    def reset(self) -> None:
        self.offset_ms = None

    def to_host_ns(self, timestamp_ms: float, domain: str, arrival_ns: int | None = None) -> int:
        if domain in ("global_time", "system_time"):
            return int(round(timestamp_ms * 1e6))
        arrival_ms = (arrival_ns if arrival_ns is not None else time.time_ns()) / 1e6
        offset = arrival_ms - timestamp_ms
        if self.offset_ms is None or offset < self.offset_ms:
            self.offset_ms = offset
        return int(round((timestamp_ms + self.offset_ms) * 1e6))


class RealsenseCamera(CameraBase):
    kind = "realsense.rgbd"
    Options = RealsenseOptions
    streams = ("color", "depth")

    def __init__(self, name: str, options: RealsenseOptions, ctx: Any = None, link_factory: Any = None):
        super().__init__(name, options, ctx)
        self.link_factory = link_factory or RealsenseLink
        self.link: Any = None
        self.info: RealsenseInfo | None = None
        self.hardware_id = options.hardware_id or options.serial
        self.clock = HostClock()
        self._last_number: int | None = None
        self._adjusted: dict[str, Any] = {}
        self.sequence_gaps = 0

    # connection ---------------------------------------------------------------------------------
    def _connect(self) -> None:
        try:
            link = self.link_factory()
            info = link.open(self.hardware_id, self.options)
        except DeviceUnavailable as exc:  # no pyrealsense2: say so under this camera's name
            raise DeviceUnavailable(self.name, exc.detail) from exc
        except RealsenseLinkLost as exc:
            raise DeviceDisconnected(
                self.name, f"cannot open RealSense {self.hardware_id or '(any)'}: {exc}"
            ) from exc
        self.link, self.info = link, info
        self.hardware_id = info.serial
        self._last_number = None
        self.clock.reset()
        self._readback = CameraSettings(
            width=self.options.width,
            height=self.options.height,
            fps=float(self.options.fps),
            trigger_mode="free_run",
        )

    def _disconnect(self) -> None:
        link, self.link = self.link, None
        if link is not None:
            link.close()

    def probe(self) -> dict[str, Any]:
        out = super().probe()
        if self.info is not None:
            out.update(
                model=self.info.name,
                firmware=self.info.firmware,
                depth_scale_m=self.info.depth_scale_m,
                imu=self.info.imu,
            )
        return out

    # settings -----------------------------------------------------------------------------------
    def _rgb_units(self) -> bool:
        """D435's RGB sensor: exposure in 100 us steps and gain 0..128 (D405: us and 16..248)."""
        return self.info is not None and not self.info.colour_from_stereo

    def _initial_settings(self) -> CameraSettings:
        o = self.options
        return CameraSettings(
            exposure_us=None if o.auto_exposure else o.exposure_us,
            gain=None if o.auto_exposure else o.gain,
            auto_exposure=True if o.auto_exposure else None,
            white_balance_k=o.white_balance_k,
        )

    def _validate(self, s: CameraSettings) -> None:
        fixed = (self.options.width, self.options.height, float(self.options.fps))
        asked = (s.width or fixed[0], s.height or fixed[1], s.fps or fixed[2])
        if asked != fixed:
            raise DeviceRejected(self.name, "resolution and fps are fixed when the pipeline starts (config)")
        if s.trigger_mode not in (None, "free_run"):
            raise DeviceRejected(
                self.name, f"trigger mode {s.trigger_mode!r}: this driver streams free-running"
            )
        rgb = self._rgb_units()
        lo, hi = (100.0, 1_000_000.0) if rgb else STEREO_EXPOSURE_US
        hi = min(hi, 1e6 / self.options.fps)
        if s.exposure_us is not None and not lo <= s.exposure_us <= hi:
            raise DeviceRejected(
                self.name,
                f"exposure {s.exposure_us:g} us outside {lo:g}..{hi:.0f} us at {self.options.fps} fps",
            )
        glo, ghi = RGB_GAIN if rgb else STEREO_GAIN
        if s.gain is not None and not glo <= s.gain <= ghi:
            raise DeviceRejected(self.name, f"gain {s.gain:g} outside {glo:g}..{ghi:g}")
        if s.white_balance_k is not None and not WB_RANGE_K[0] <= s.white_balance_k <= WB_RANGE_K[1]:
            raise DeviceRejected(self.name, f"white balance {s.white_balance_k:g} K outside {WB_RANGE_K}")

    def _apply(self, settings: CameraSettings) -> CameraSettings:
        if self.link is None:
            raise DeviceDisconnected(self.name, "camera is not connected")
        self._validate(settings)
        scale = 100.0 if self._rgb_units() else 1.0  # us per device exposure unit
        try:
            if settings.auto_exposure:
                self.link.set_option("enable_auto_exposure", 1)
            elif settings.exposure_us is not None or settings.gain is not None:
                self.link.set_option("enable_auto_exposure", 0)  # manual values are ignored while AE runs
                if settings.exposure_us is not None:
                    self.link.set_option("exposure", max(1.0, round(settings.exposure_us / scale)))
                if settings.gain is not None:
                    self.link.set_option("gain", settings.gain)
            if settings.auto_white_balance:
                self.link.set_option("enable_auto_white_balance", 1)
            elif settings.white_balance_k is not None:
                self.link.set_option("enable_auto_white_balance", 0)
                self.link.set_option("white_balance", settings.white_balance_k)
        except RealsenseLinkLost as exc:
            raise self.lost(f"USB error setting options: {exc}") from exc
        return self._settle(settings)

    def _settle(self, settings: CameraSettings) -> CameraSettings:
        """Read frames until their metadata shows the request (``settle_frames`` at most)."""
        wanted = CameraSettings(
            exposure_us=settings.exposure_us, gain=settings.gain, white_balance_k=settings.white_balance_k
        )
        deadline = Deadline(max(2.0, 3 * self.options.settle_frames / self.options.fps))
        last = self._readback
        for _ in range(self.options.settle_frames):
            last = self._settings_from(self._next_frames(deadline)["metadata"])
            self.stats.stale_discarded += 1
            if settings.auto_exposure or not settings_differ(wanted, last, self.options.settings_tolerance):
                break
        adjusted = (
            {} if settings.auto_exposure else settings_differ(wanted, last, self.options.settings_tolerance)
        )
        if adjusted:  # the RGB sensor snaps exposure to its own list: report what it does, and say so
            log.warning("RealSense applied other values than asked", device=self.name, adjusted=adjusted)
        self._adjusted = adjusted
        return last

    def _settings_from(self, md: dict[str, float]) -> CameraSettings:
        """Settings as the frame metadata states them (options read back where metadata lacks them)."""
        scale = 100.0 if self._rgb_units() else 1.0
        exposure, gain, wb, auto = (
            md[key] if key in md else self.link.get_option(option)
            for key, option in (
                ("actual_exposure", "exposure"),
                ("gain_level", "gain"),
                ("white_balance", "white_balance"),
                ("auto_exposure", "enable_auto_exposure"),
            )
        )
        return CameraSettings(
            width=self.options.width,
            height=self.options.height,
            fps=float(self.options.fps),
            exposure_us=exposure * scale,
            gain=gain,
            white_balance_k=wb or None,
            auto_exposure=bool(auto),
            auto_white_balance=bool(self.link.get_option("enable_auto_white_balance")),
            trigger_mode="free_run",
        )

    # capture ------------------------------------------------------------------------------------
    def _next_frames(self, deadline: Deadline) -> dict[str, Any]:
        def fetch(remaining: float) -> dict[str, Any] | None:
            try:
                return self.link.next_frames(remaining)
            except RealsenseLinkLost as exc:
                raise self.lost(f"USB link lost: {exc}") from exc

        def check(got: dict[str, Any]) -> str | None:
            return got.get("problem") or self._check(got)

        return next_good(self.name, deadline, fetch, check, self.stats, "frame set")

    def _check(self, got: dict[str, Any]) -> str | None:
        color, depth = got["color"]["image"], got["depth"]["image"]
        size = (self.options.height, self.options.width)
        if color.shape != size + (3,) or color.dtype != np.uint8:
            return f"colour is {color.dtype} {color.shape}, expected uint8 {size + (3,)}"
        if depth.shape != size or depth.dtype != np.uint16:
            return f"depth is {depth.dtype} {depth.shape}, expected uint16 {size} (aligned to colour)"
        return None

    def _capture(self, trigger: Trigger, deadline: Deadline) -> FrameSet:
        if self.link is None:
            raise self.lost("camera is not connected")
        while True:  # frames buffered before the trigger are not its frames
            got = self._next_frames(deadline)
            capture_ns = self._host_ns(got["color"])
            if capture_ns < trigger.requested_ns - 2_000_000 and not deadline.expired():
                self.stats.stale_discarded += 1
                self._note_number(got["color"]["number"])
                continue
            break
        self._note_number(got["color"]["number"])
        frames = {}
        for stream in self.streams:
            part = got[stream]
            frames[stream] = Frame(
                stream=stream,
                image=np.ascontiguousarray(part["image"]),
                capture_ns=self._host_ns(part),
                sequence=part["number"],
                device_ts_ns=None if part["sensor_ts_us"] is None else part["sensor_ts_us"] * 1000,
            )
        scale = self.info.depth_scale_m
        frames["depth"].extra["depth_scale_m"] = scale
        if abs(scale - 0.001) > 1e-6:  # recorded depth is mm: convert other scales now, loudly
            frames["depth"].image = np.clip(frames["depth"].image * (scale / 0.001) + 0.5, 0, 65535).astype(
                np.uint16
            )
            frames["depth"].extra["depth_rescaled_from_m"] = scale
        settings = self._settings_from(got["metadata"])
        self._readback = settings
        extra: dict[str, Any] = {
            "depth_units": "mm",
            "depth_scale_m": scale,
            "aligned_to": "color",
            "timestamp_domain": got["color"]["domain"],
            "sequence_gaps": self.sequence_gaps,
            "model": self.info.name,
        }
        if self._adjusted:
            extra["settings_adjusted"] = {k: list(v) for k, v in self._adjusted.items()}
        if self.options.imu:
            extra["imu"] = self._imu()
        return FrameSet(
            camera=self.name,
            trigger_id=trigger.trigger_id,
            frames=frames,
            settings=settings.to_dict(),
            intrinsics={**self.info.intrinsics, "depth_scale_m": scale},
            extra=extra,
        )

    def _host_ns(self, part: dict[str, Any]) -> int:
        return self.clock.to_host_ns(part["timestamp_ms"], part["domain"])

    def _note_number(self, number: int) -> None:
        if self._last_number is not None and number > self._last_number + 1:
            self.sequence_gaps += number - self._last_number - 1
        self._last_number = number

    def _imu(self) -> list[dict[str, Any]]:
        try:
            samples = self.link.imu_samples()
        except RealsenseLinkLost as exc:
            raise self.lost(f"USB error on the IMU stream: {exc}") from exc
        accel = [s for s in samples if s["kind"] == "accel"]
        gyro = [s for s in samples if s["kind"] == "gyro"]
        out = []
        for a in accel:  # each accelerometer sample with the gyro sample nearest in time
            g = min(gyro, key=lambda s: abs(s["t_ms"] - a["t_ms"]), default=None)
            out.append(
                {
                    "t_ns": self.clock.to_host_ns(
                        a["t_ms"], "global_time" if self.options.global_time else "hardware_clock"
                    ),
                    "accel_mps2": a["xyz"],
                    "gyro_rps": g["xyz"] if g else None,
                }
            )
        return out
