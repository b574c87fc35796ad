"""Raspberry Pi cameras (HQ camera IMX477, Camera Module 3 ...) through picamera2 / libcamera.

picamera2 is optional: it exists only on Raspberry Pi OS (``sudo apt install python3-picamera2``), so it
is imported when the camera is opened and its absence is a ``DeviceUnavailable`` with that hint.

- Identity: libcamera's camera ``Id`` (the sensor's device-tree path, e.g. ``.../imx477@1a``) is the
  hardware id; a reopen looks the camera up by it, not by its number.
- Manual controls go through ``set_controls`` (``ExposureTime`` us, ``AnalogueGain``, ``AeEnable``,
  ``AwbEnable``, ``ColourGains``), validated against the ranges the camera advertises
  (``camera_controls``). libcamera applies controls a few frames later and clamps or quantises them, so
  ``configure()`` waits (``settle_frames`` at most) for frames whose metadata shows the change; the next
  frame set carries the metadata values (``ExposureTime``, ``AnalogueGain``, ``ColourTemperature``).
- Every capture is a request waited on with the grab's deadline (``picam2.wait(job, timeout)``);
  ``SensorTimestamp`` (CLOCK_MONOTONIC, start of exposure) is mapped to the host clock.
"""

from __future__ import annotations

import time
from typing import Any, Literal

import cv2
import numpy as np
import structlog
from pydantic import BaseModel, ConfigDict, Field

from agent.drivers.base import CameraSettings, Deadline, Frame, FrameSet, Trigger
from agent.drivers.camera_common import CameraBase, monotonic_to_wall_ns, settings_differ
from agent.errors import (
    DeviceDisconnected,
    DeviceError,
    DeviceRejected,
    DeviceTimeout,
    DeviceUnavailable,
    ProtocolError,
)

log = structlog.get_logger("phenorig.picamera")

INSTALL_HINT = (
    "picamera2 is not installed; on Raspberry Pi OS: sudo apt install python3-picamera2 "
    "(it needs libcamera and is not available off the Pi)"
)


def load_picamera2() -> Any:
    try:
        from picamera2 import Picamera2
    except ImportError as exc:
        raise DeviceUnavailable("picamera", INSTALL_HINT) from exc
    return Picamera2


class PiCameraOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    camera_num: int = Field(default=0, ge=0, le=7, description="used the first time only; then the id")
    hardware_id: str | None = Field(default=None, description="libcamera camera Id to open")
    width: int = Field(default=4056, ge=64, le=9152)
    height: int = Field(default=3040, ge=64, le=6944)
    exposure_us: float | None = Field(default=10_000.0, ge=1, le=10_000_000)
    gain: float | None = Field(default=1.0, ge=1.0, le=22.26)  # IMX477 analogue gain
    auto_exposure: bool = False
    colour_gains: tuple[float, float] | None = Field(
        default=None, description="(red, blue): fixes white balance"
    )
    auto_white_balance: bool = True
    trigger_mode: Literal["free_run", "software", "external"] = "software"
    buffer_count: int = Field(default=2, ge=1, le=8)
    settle_frames: int = Field(default=8, ge=1, le=60)
    settings_tolerance: float = Field(default=0.03, ge=0, le=1)


class PiCamera(CameraBase):
    kind = "picamera"
    Options = PiCameraOptions
    streams = ("color",)

    def __init__(self, name: str, options: PiCameraOptions, ctx: Any = None, picamera2_class: Any = None):
        super().__init__(name, options, ctx)
        self._picamera2_class = picamera2_class
        self.cam: Any = None
        self.model: str | None = None
        self._adjusted: dict[str, Any] = {}
        self._sequence = 0
        self._colour_gains: tuple[float, float] | None = options.colour_gains

    # connection ---------------------------------------------------------------------------------
    def _library(self) -> Any:
        if self._picamera2_class is None:
            try:
                self._picamera2_class = load_picamera2()
            except DeviceUnavailable as exc:
                raise DeviceUnavailable(self.name, exc.detail) from exc
        return self._picamera2_class

    def _find(self, Picamera2: Any) -> int:
        cameras = Picamera2.global_camera_info()
        if self.hardware_id is None:
            if self.options.camera_num >= len(cameras):
                raise DeviceDisconnected(
                    self.name, f"no camera number {self.options.camera_num} ({len(cameras)} cameras found)"
                )
            return self.options.camera_num
        for index, info in enumerate(cameras):
            if info.get("Id") == self.hardware_id:
                return int(info.get("Num", index))
        raise DeviceDisconnected(self.name, f"camera {self.hardware_id} is not connected")

    def _connect(self) -> None:
        Picamera2 = self._library()
        num = self._find(Picamera2)
        try:
            cam = Picamera2(camera_num=num)
            info = Picamera2.global_camera_info()[num]
            config = cam.create_still_configuration(
                main={"size": (self.options.width, self.options.height), "format": "RGB888"},
                buffer_count=self.options.buffer_count,
            )
            cam.configure(config)
            cam.start()
            actual = cam.camera_configuration()  # what libcamera settled on (sizes may be aligned)
        except (RuntimeError, OSError, IndexError) as exc:
            raise DeviceDisconnected(self.name, f"cannot start camera {num}: {exc}") from exc
        self.cam = cam
        self.hardware_id = info.get("Id")
        self.model = info.get("Model")
        size = tuple(actual["main"]["size"])
        if size != (self.options.width, self.options.height):
            self._disconnect()
            raise DeviceRejected(
                self.name,
                f"camera gives {size[0]}x{size[1]}, configured {self.options.width}x{self.options.height}",
            )
        self._readback = CameraSettings(width=size[0], height=size[1], trigger_mode=self.options.trigger_mode)

    def _disconnect(self) -> None:
        cam, self.cam = self.cam, None
        if cam is None:
            return
        for step in (cam.stop, cam.close):
            try:
                step()
            except Exception as exc:  # a camera that vanished may fail to stop; it is released anyway
                log.warning("picamera2 release step failed", device=self.name, error=str(exc))

    def probe(self) -> dict[str, Any]:
        return {**super().probe(), "model": self.model}

    # settings -----------------------------------------------------------------------------------
    def _initial_settings(self) -> CameraSettings:
        o = self.options
        return CameraSettings(
            exposure_us=None if o.auto_exposure else o.exposure_us,
            gain=None if o.auto_exposure else o.gain,
            auto_exposure=o.auto_exposure,
            auto_white_balance=o.auto_white_balance if o.colour_gains is None else False,
        )

    def _controls_for(self, s: CameraSettings) -> dict[str, Any]:
        if s.width is not None or s.height is not None or s.fps is not None:
            if (s.width or self.options.width, s.height or self.options.height) != (
                self.options.width,
                self.options.height,
            ):
                raise DeviceRejected(self.name, "the frame size is fixed by the configuration")
            if s.fps is not None:
                raise DeviceRejected(self.name, "set the frame rate through exposure (stills configuration)")
        if s.trigger_mode is not None and s.trigger_mode != self.options.trigger_mode:
            raise DeviceRejected(self.name, "the trigger mode is fixed by the configuration")
        if s.white_balance_k is not None:
            raise DeviceRejected(
                self.name,
                "libcamera fixes white balance by colour gains, not kelvin: "
                "set colour_gains in the config, or auto_white_balance",
            )
        controls: dict[str, Any] = {}
        if s.auto_exposure is not None:
            controls["AeEnable"] = bool(s.auto_exposure)
        if s.exposure_us is not None:
            controls["ExposureTime"] = int(round(s.exposure_us))
            controls.setdefault("AeEnable", False)
        if s.gain is not None:
            controls["AnalogueGain"] = float(s.gain)
            controls.setdefault("AeEnable", False)
        if s.auto_white_balance is not None:
            controls["AwbEnable"] = bool(s.auto_white_balance)
            if not s.auto_white_balance and self._colour_gains is not None:
                controls["ColourGains"] = tuple(self._colour_gains)
        available = getattr(self.cam, "camera_controls", {})
        for key, value in controls.items():
            if key not in available:
                raise DeviceRejected(self.name, f"this camera has no {key} control")
            lo, hi, _default = available[key]
            values = value if isinstance(value, tuple) else (value,)
            for v in values:
                if isinstance(v, bool) or lo is None or hi is None:
                    continue
                if not lo <= v <= hi:
                    raise DeviceRejected(self.name, f"{key} = {v} outside the camera's range {lo}..{hi}")
        return controls

    def _settings_from(self, md: dict[str, Any]) -> CameraSettings:
        r = self._readback
        return CameraSettings(
            width=r.width,
            height=r.height,
            fps=1e6 / md["FrameDuration"] if md.get("FrameDuration") else None,
            exposure_us=float(md["ExposureTime"]) if "ExposureTime" in md else None,
            gain=float(md["AnalogueGain"]) if "AnalogueGain" in md else None,
            white_balance_k=float(md["ColourTemperature"]) if md.get("ColourTemperature") else None,
            auto_exposure=r.auto_exposure,
            auto_white_balance=r.auto_white_balance,
            trigger_mode=self.options.trigger_mode,
        )

    def _apply(self, settings: CameraSettings) -> CameraSettings:
        if self.cam is None:
            raise DeviceDisconnected(self.name, "camera is not connected")
        controls = self._controls_for(settings)
        if not controls:
            return self.settings()
        try:
            self.cam.set_controls(controls)
        except RuntimeError as exc:  # picamera2 refuses unknown/ill-typed controls
            raise DeviceRejected(self.name, f"camera refused {controls}: {exc}") from exc
        auto = dict(self._readback.__dict__)
        if "AeEnable" in controls:
            auto["auto_exposure"] = controls["AeEnable"]
        if "AwbEnable" in controls:
            auto["auto_white_balance"] = controls["AwbEnable"]
        self._readback = CameraSettings(**auto)
        wanted = CameraSettings(exposure_us=settings.exposure_us, gain=settings.gain)
        deadline = Deadline(max(2.0, self.options.settle_frames * 0.5))
        md: dict[str, Any] = {}
        for _ in range(self.options.settle_frames):
            _, md = self._request(deadline, want_image=False)
            self.stats.stale_discarded += 1
            if controls.get("AeEnable") or not settings_differ(
                wanted, self._settings_from(md), self.options.settings_tolerance
            ):
                break
        readback = self._settings_from(md)
        self._adjusted = (
            {}
            if controls.get("AeEnable")
            else settings_differ(wanted, readback, self.options.settings_tolerance)
        )
        if self._adjusted:
            log.warning("camera applied other values than asked", device=self.name, adjusted=self._adjusted)
        return readback

    # capture ------------------------------------------------------------------------------------
    def _request(
        self, deadline: Deadline, want_image: bool = True
    ) -> tuple[np.ndarray | None, dict[str, Any]]:
        """One completed request within the deadline: (BGR array or None, metadata)."""
        try:
            job = self.cam.capture_request(wait=False)
            request = self.cam.wait(job, timeout=max(deadline.remaining(), 0.001))
        except TimeoutError:
            raise DeviceTimeout(self.name, f"no frame within {deadline.seconds:.2f} s") from None
        except (RuntimeError, OSError) as exc:  # libcamera lost the sensor (ribbon, power)
            raise self.lost(f"capture failed: {exc}") from exc
        try:
            md = dict(request.get_metadata())
            image = request.make_array("main") if want_image else None
        finally:
            request.release()  # buffers go back to libcamera, or the pipeline stalls
        return image, md

    def _capture(self, trigger: Trigger, deadline: Deadline) -> FrameSet:
        if self.cam is None:
            raise self.lost("camera is not connected")
        bad, problem = 0, None
        while True:
            if bad and deadline.expired():
                raise ProtocolError(self.name, f"{bad} bad frames and no good one: {problem}")
            try:
                image, md = self._request(deadline)
            except DeviceTimeout:
                if bad:
                    raise ProtocolError(self.name, f"{bad} bad frames and no good one: {problem}") from None
                raise
            sensor_ns = md.get("SensorTimestamp")
            capture_ns = monotonic_to_wall_ns(sensor_ns) if sensor_ns else time.time_ns()
            problem = self._check(image)
            if problem is not None:
                bad += 1
                self.stats.bad_frames += 1
                if bad == 1:
                    log.warning("bad frame dropped", device=self.name, problem=problem)
                continue
            if (
                self.options.trigger_mode != "free_run"
                and capture_ns < trigger.requested_ns - 1_000_000
                and not deadline.expired()
            ):
                self.stats.stale_discarded += 1  # exposure began before the trigger: not this trigger's frame
                continue
            break
        self._sequence += 1
        settings = self._settings_from(md)
        self._readback = settings
        extra: dict[str, Any] = {"model": self.model}
        if "ColourGains" in md:
            extra["colour_gains"] = list(md["ColourGains"])
        if "SensorTemperature" in md:
            extra["sensor_temperature_c"] = md["SensorTemperature"]
        if self._adjusted:
            extra["settings_adjusted"] = {k: list(v) for k, v in self._adjusted.items()}
        rgb = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)  # libcamera "RGB888" is B, G, R in memory
        frame = Frame(
            stream="color", image=rgb, capture_ns=capture_ns, sequence=self._sequence, device_ts_ns=sensor_ns
        )
        return FrameSet(
            camera=self.name,
            trigger_id=trigger.trigger_id,
            frames={"color": frame},
            settings=settings.to_dict(),
            extra=extra,
        )

    def _check(self, image: Any) -> str | None:
        if (
            not isinstance(image, np.ndarray)
            or image.ndim != 3
            or image.shape[2] != 3
            or image.dtype != np.uint8
        ):
            return f"unexpected array {getattr(image, 'dtype', None)} {getattr(image, 'shape', None)}"
        if image.shape[:2] != (self.options.height, self.options.width):
            return f"frame is {image.shape[1]}x{image.shape[0]}"
        return None

    def grab(self, trigger: Trigger, timeout: float) -> FrameSet:
        try:
            return super().grab(trigger, timeout)
        except DeviceError:
            raise
        except ImportError as exc:
            raise DeviceUnavailable(self.name, INSTALL_HINT) from exc
