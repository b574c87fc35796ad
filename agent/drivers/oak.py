"""Luxonis OAK-D (depthai 3.x): colour + stereo depth aligned to colour, one frame set per Sync group.

On the device: colour camera (CAM_A), the two mono cameras (CAM_B/CAM_C) feeding StereoDepth aligned to
CAM_A at the colour resolution, and a Sync node that groups colour, depth (and optionally the rectified
left/right) by timestamp into one ``MessageGroup``. Runtime exposure / ISO / white balance go through
the colour camera's control queue; what the sensor actually used is read back from each frame's own
metadata (``getExposureTime``, ``getSensitivity``, ``getColorTemperature``), never from the request.
Frame sync: FSIN as output (this camera leads a group), input (it follows), or external trigger
snapshots (each FSIN edge exposes one frame: the strobe controller's line).

The depthai calls live in one thin class, ``DepthaiLink`` (the seam, ``OakLink``): it builds and runs
the pipeline and hands over ``dai.ImgFrame`` groups, IMU packets and control messages. ``OakCamera``
above it does everything else (settings and their read-back, deadlines, validation, time mapping,
sequence gaps, X_LINK_ERROR handling and reopening by device id) and is tested against a fake link that
feeds synthetic ``dai.ImgFrame``s through a real host-side Sync node built by ``build_sync``.
"""

from __future__ import annotations

import datetime
import time
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
import structlog
from pydantic import BaseModel, ConfigDict, Field

from agent.drivers.base import CameraSettings, Deadline, Frame, FrameSet, Trigger
from agent.drivers.camera_common import CameraBase, next_good, settings_differ
from agent.errors import (
    DeviceDisconnected,
    DeviceError,
    DeviceRejected,
    DeviceUnavailable,
    ProtocolError,
)

log = structlog.get_logger("phenorig.oak")

EXPOSURE_RANGE_US = (1, 33_000)  # OAK colour sensors (IMX378/IMX214): 1 us .. 33 ms
ISO_RANGE = (100, 1600)
WB_RANGE_K = (1000, 12000)


def _dai():
    try:
        import depthai
    except ImportError as exc:  # an agent without depthai still loads every other driver
        raise DeviceUnavailable("oak", "depthai is not installed (pip install depthai>=3.12)") from exc
    return depthai


class OakOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    device_id: str | None = Field(
        default=None, description="device id (MxId); None = first found, then locked"
    )
    width: int = Field(default=1280, ge=64, le=4056)
    height: int = Field(default=720, ge=64, le=3040)
    fps: float = Field(default=30.0, gt=0, le=60)
    mono_width: int = Field(default=640, ge=64, le=1280)
    mono_height: int = Field(default=400, ge=64, le=800)
    left_right: bool = Field(default=False, description="also publish the rectified mono images")
    exposure_us: float | None = Field(default=5000.0, ge=1, le=33_000)  # depthai: 1..33000 us
    iso: int | None = Field(default=400, ge=100, le=1600)
    white_balance_k: float | None = Field(default=None, ge=1000, le=12000)
    auto_exposure: bool = False
    sync_threshold_ms: float = Field(default=10.0, gt=0, le=100, description="Sync node grouping window")
    frame_sync: Literal["off", "output", "input"] = Field(default="off", description="FSIN role")
    trigger_mode: Literal["free_run", "external"] = "free_run"
    imu: bool = False
    imu_rate_hz: int = Field(default=200, ge=10, le=500)
    settle_frames: int = Field(default=10, ge=1, le=120, description="frames a control may take to show")
    settings_tolerance: float = Field(default=0.03, ge=0, le=1)
    hardware_id: str | None = None

    def stream_names(self) -> tuple[str, ...]:
        return ("color", "depth", "left", "right") if self.left_right else ("color", "depth")


@dataclass
class OakDeviceInfo:
    device_id: str
    name: str = "OAK"
    intrinsics: dict[str, Any] = field(default_factory=dict)  # colour camera at the output size
    baseline_m: float | None = None
    imu: bool = False


class OakLinkLost(Exception):
    """The XLink connection failed (X_LINK_ERROR, closed queue, device gone)."""


class OakLink(Protocol):
    """The depthai seam: everything OakCamera needs from the device, nothing more."""

    def open(self, device_id: str | None, options: OakOptions) -> OakDeviceInfo: ...

    def next_group(self, timeout_s: float) -> dict[str, Any] | None:
        """The next synced group {stream: dai.ImgFrame}, None on timeout; raises OakLinkLost."""
        ...

    def imu_packets(self) -> list[Any]:
        """IMU packets received since the last call (never blocks)."""
        ...

    def send_control(self, control: Any) -> None:
        """A dai.CameraControl for the colour camera."""
        ...

    def close(self) -> None: ...


def build_sync(pipeline: Any, streams: tuple[str, ...], threshold_ms: float, *, on_host: bool = False) -> Any:
    """The Sync node grouping ``streams`` by timestamp (on the device, or on the host for replay/tests)."""
    dai = _dai()
    sync = pipeline.create(dai.node.Sync)
    sync.setSyncThreshold(datetime.timedelta(milliseconds=threshold_ms))
    if on_host:
        sync.setRunOnHost(True)
    for name in streams:
        sync.inputs[name].setBlocking(False)
        sync.inputs[name].setMaxSize(2)
    return sync


def xlink_lost(exc: BaseException) -> bool:
    """Whether a depthai exception means the link is gone (rather than a programming error)."""
    dai = _dai()
    if isinstance(exc, (dai.XLinkError, dai.MessageQueue.QueueException)):
        return True
    text = str(exc)
    return isinstance(exc, RuntimeError) and (
        "X_LINK" in text or "Communication exception" in text or "closed" in text.lower()
    )


def control_for(settings: CameraSettings) -> Any | None:
    """The dai.CameraControl that asks for these settings (None if nothing to change)."""
    dai = _dai()
    ctrl = dai.CameraControl()
    touched = False
    if settings.auto_exposure:
        ctrl.setAutoExposureEnable()
        touched = True
    elif settings.exposure_us is not None or settings.gain is not None:
        exposure = int(round(settings.exposure_us if settings.exposure_us is not None else 5000))
        iso = int(round((settings.gain if settings.gain is not None else 1.0) * 100))
        ctrl.setManualExposure(exposure, iso)
        touched = True
    if settings.auto_white_balance:
        ctrl.setAutoWhiteBalanceMode(dai.CameraControl.AutoWhiteBalanceMode.AUTO)
        touched = True
    elif settings.white_balance_k is not None:
        ctrl.setManualWhiteBalance(int(round(settings.white_balance_k)))
        touched = True
    return ctrl if touched else None


class DepthaiLink:
    """The real device behind the seam (needs an OAK on USB/PoE; not exercised in CI)."""

    def __init__(self):
        self.dai = _dai()
        self.device = None
        self.pipeline = None
        self._group_q = None
        self._ctrl_q = None
        self._imu_q = None

    def open(self, device_id: str | None, options: OakOptions) -> OakDeviceInfo:
        dai = self.dai
        try:
            if device_id:
                found, info = dai.Device.getDeviceById(device_id)
                if not found:
                    raise OakLinkLost(f"no OAK with id {device_id} is connected")
                self.device = dai.Device(info)
            else:
                self.device = dai.Device()
            self.pipeline = dai.Pipeline(self.device)
            self._build(options)
            self.pipeline.start()
            calib = self.device.readCalibration()
            k = calib.getCameraIntrinsics(dai.CameraBoardSocket.CAM_A, options.width, options.height)
            baseline_cm = calib.getBaselineDistance(dai.CameraBoardSocket.CAM_C, dai.CameraBoardSocket.CAM_B)
            intrinsics = {
                "width": options.width,
                "height": options.height,
                "fx": k[0][0],
                "fy": k[1][1],
                "cx": k[0][2],
                "cy": k[1][2],
            }
            return OakDeviceInfo(
                device_id=self.device.getDeviceId(),
                name=self.device.getDeviceName(),
                intrinsics=intrinsics,
                baseline_m=baseline_cm / 100.0,
                imu=options.imu and self.device.getConnectedIMU() not in ("", "NONE"),
            )
        except OakLinkLost:
            self.close()
            raise
        except RuntimeError as exc:
            self.close()
            raise OakLinkLost(str(exc)) from exc

    def _build(self, o: OakOptions) -> None:
        dai, p = self.dai, self.pipeline
        color = p.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_A, sensorFps=o.fps)
        left = p.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_B, sensorFps=o.fps)
        right = p.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_C, sensorFps=o.fps)
        for cam in (color, left, right):
            if o.frame_sync != "off":
                role = (
                    dai.CameraControl.FrameSyncMode.OUTPUT
                    if o.frame_sync == "output"
                    else dai.CameraControl.FrameSyncMode.INPUT
                )
                cam.initialControl.setFrameSyncMode(role)
            if o.trigger_mode == "external":
                cam.initialControl.setExternalTrigger(1, 0)  # one frame per FSIN edge, none discarded
        if not o.auto_exposure and o.exposure_us is not None:  # the first frames already use the config
            color.initialControl.setManualExposure(int(o.exposure_us), int(o.iso or 100))
        if o.white_balance_k is not None:
            color.initialControl.setManualWhiteBalance(int(o.white_balance_k))
        color_out = color.requestOutput((o.width, o.height), dai.ImgFrame.Type.BGR888i, fps=o.fps)
        stereo = p.create(dai.node.StereoDepth).build(
            left.requestOutput((o.mono_width, o.mono_height), fps=o.fps),
            right.requestOutput((o.mono_width, o.mono_height), fps=o.fps),
            presetMode=dai.node.StereoDepth.PresetMode.DEFAULT,
        )
        stereo.setDepthAlign(dai.CameraBoardSocket.CAM_A)
        stereo.setOutputSize(o.width, o.height)
        stereo.setLeftRightCheck(True)
        stereo.setSubpixel(True)
        sync = build_sync(p, o.stream_names(), o.sync_threshold_ms)
        color_out.link(sync.inputs["color"])
        stereo.depth.link(sync.inputs["depth"])
        if o.left_right:
            stereo.rectifiedLeft.link(sync.inputs["left"])
            stereo.rectifiedRight.link(sync.inputs["right"])
        self._group_q = sync.out.createOutputQueue(maxSize=4, blocking=False)
        self._ctrl_q = color.inputControl.createInputQueue()
        if o.imu:
            imu = p.create(dai.node.IMU)
            imu.enableIMUSensor([dai.IMUSensor.ACCELEROMETER_RAW, dai.IMUSensor.GYROSCOPE_RAW], o.imu_rate_hz)
            imu.setBatchReportThreshold(1)
            imu.setMaxBatchReports(20)
            self._imu_q = imu.out.createOutputQueue(maxSize=50, blocking=False)

    def next_group(self, timeout_s: float) -> dict[str, Any] | None:
        try:
            group = self._group_q.get(datetime.timedelta(seconds=max(timeout_s, 0.0)))
        except Exception as exc:
            if xlink_lost(exc):
                raise OakLinkLost(str(exc)) from exc
            raise
        if group is None:
            return None
        return {name: msg for name, msg in group}

    def imu_packets(self) -> list[Any]:
        if self._imu_q is None:
            return []
        try:
            return [p for data in self._imu_q.tryGetAll() for p in data.packets]
        except Exception as exc:
            if xlink_lost(exc):
                raise OakLinkLost(str(exc)) from exc
            raise

    def send_control(self, control: Any) -> None:
        try:
            self._ctrl_q.send(control)
        except Exception as exc:
            if xlink_lost(exc):
                raise OakLinkLost(str(exc)) from exc
            raise

    def close(self) -> None:
        for thing in (self.pipeline, self.device):
            try:
                if thing is self.pipeline and thing is not None:
                    thing.stop()
                elif thing is not None:
                    thing.close()
            except Exception as exc:  # closing a dead link may fail; it is released either way
                log.warning("OAK close failed", error=str(exc))
        self.pipeline = self.device = None


def _ns(delta: datetime.timedelta) -> int:
    return (delta.days * 86_400 + delta.seconds) * 1_000_000_000 + delta.microseconds * 1000


class OakCamera(CameraBase):
    kind = "oak.rgbd"
    Options = OakOptions

    def __init__(self, name: str, options: OakOptions, ctx: Any = None, link_factory: Any = None):
        super().__init__(name, options, ctx)
        self.streams = options.stream_names()
        self.link_factory = link_factory or DepthaiLink
        self.link: Any = None
        self.info: OakDeviceInfo | None = None
        self.hardware_id = options.hardware_id or options.device_id
        self._last_seq: int | None = None
        self._adjusted: dict[str, Any] = {}
        self.sequence_gaps = 0

    # connection ---------------------------------------------------------------------------------
    def _connect(self) -> None:
        link = self.link_factory()
        try:
            info = link.open(self.hardware_id, self.options)
        except OakLinkLost as exc:
            raise DeviceDisconnected(
                self.name, f"cannot open OAK {self.hardware_id or '(any)'}: {exc}"
            ) from exc
        if self.hardware_id is not None and info.device_id != self.hardware_id:
            link.close()
            raise DeviceDisconnected(self.name, f"asked for OAK {self.hardware_id}, got {info.device_id}")
        self.link, self.info = link, info
        self.hardware_id = info.device_id
        self._last_seq = None
        self._readback = CameraSettings(
            width=self.options.width,
            height=self.options.height,
            fps=self.options.fps,
            trigger_mode=self.options.trigger_mode,
        )

    def _disconnect(self) -> None:
        link, self.link = self.link, None
        if link is not None:
            try:
                link.close()
            except Exception as exc:
                log.warning("OAK close failed", device=self.name, error=str(exc))

    def probe(self) -> dict[str, Any]:
        out = super().probe()
        if self.info is not None:
            out.update(model=self.info.name, baseline_m=self.info.baseline_m, imu=self.info.imu)
        return out

    # settings -----------------------------------------------------------------------------------
    def _initial_settings(self) -> CameraSettings:
        o = self.options
        return CameraSettings(
            exposure_us=None if o.auto_exposure else o.exposure_us,
            gain=None if o.auto_exposure or o.iso is None else o.iso / 100,
            auto_exposure=o.auto_exposure or None,
            white_balance_k=o.white_balance_k,
        )

    def _validate(self, s: CameraSettings) -> None:
        if s.width is not None or s.height is not None or s.fps is not None:
            if (
                s.width or self.options.width,
                s.height or self.options.height,
                s.fps or self.options.fps,
            ) != (self.options.width, self.options.height, self.options.fps):
                raise DeviceRejected(
                    self.name, "resolution and fps are fixed when the pipeline is built (config)"
                )
        if s.trigger_mode is not None and s.trigger_mode != self.options.trigger_mode:
            raise DeviceRejected(self.name, "the trigger mode is set when the pipeline is built (config)")
        if s.exposure_us is not None:
            limit = min(EXPOSURE_RANGE_US[1], 1e6 / self.options.fps)
            if not EXPOSURE_RANGE_US[0] <= s.exposure_us <= limit:
                raise DeviceRejected(
                    self.name,
                    f"exposure {s.exposure_us:g} us outside {EXPOSURE_RANGE_US[0]}.."
                    f"{limit:.0f} us at {self.options.fps:g} fps",
                )
        if s.gain is not None and not ISO_RANGE[0] <= s.gain * 100 <= ISO_RANGE[1]:
            raise DeviceRejected(self.name, f"ISO {s.gain * 100:g} outside {ISO_RANGE[0]}..{ISO_RANGE[1]}")
        if s.white_balance_k is not None and not WB_RANGE_K[0] <= s.white_balance_k <= WB_RANGE_K[1]:
            raise DeviceRejected(self.name, f"white balance {s.white_balance_k:g} K outside {WB_RANGE_K}")

    def _apply(self, settings: CameraSettings) -> CameraSettings:
        """Send one control, then wait (``settle_frames`` at most) for frames that show it: the first frame
        set after ``configure()`` returns was taken with the new settings, and carries their read-back."""
        if self.link is None:
            raise DeviceDisconnected(self.name, "camera is not connected")
        self._validate(settings)
        if settings.exposure_us is not None and settings.gain is None:
            settings = settings.merged(
                CameraSettings(gain=self._readback.gain or (self.options.iso or 100) / 100)
            )
        ctrl = control_for(settings)
        if ctrl is None:
            return self.settings()
        try:
            self.link.send_control(ctrl)
        except OakLinkLost as exc:
            raise self.lost(f"X_LINK error sending control: {exc}") from exc
        wanted = CameraSettings(
            exposure_us=settings.exposure_us, gain=settings.gain, white_balance_k=settings.white_balance_k
        )
        deadline = Deadline(max(2.0, 3 * self.options.settle_frames / self.options.fps))
        last = None
        for _ in range(self.options.settle_frames):
            group = self._next_group(deadline)
            last = self._settings_from(group["color"])
            self.stats.stale_discarded += 1
            if settings.auto_exposure or not settings_differ(wanted, last, self.options.settings_tolerance):
                break
        adjusted = (
            {} if settings.auto_exposure else settings_differ(wanted, last, self.options.settings_tolerance)
        )
        if adjusted:  # the sensor clamps or quantises: report what it does, and say so
            log.warning("OAK applied other values than asked", device=self.name, adjusted=adjusted)
        self._adjusted = adjusted
        if settings.auto_exposure is not None:
            last.auto_exposure = settings.auto_exposure
        elif settings.exposure_us is not None:
            last.auto_exposure = False
        if settings.auto_white_balance is not None:
            last.auto_white_balance = settings.auto_white_balance
        elif settings.white_balance_k is not None:
            last.auto_white_balance = False
        return last

    def _settings_from(self, color: Any) -> CameraSettings:
        exposure_us = _ns(color.getExposureTime()) / 1000.0
        iso = color.getSensitivity()
        wb = color.getColorTemperature()
        return CameraSettings(
            width=color.getWidth(),
            height=color.getHeight(),
            fps=self.options.fps,
            exposure_us=exposure_us or None,
            gain=iso / 100.0 if iso else None,
            white_balance_k=float(wb) if wb else None,
            auto_exposure=self._readback.auto_exposure,
            auto_white_balance=self._readback.auto_white_balance,
            trigger_mode=self.options.trigger_mode,
        )

    # capture ------------------------------------------------------------------------------------
    def _next_group(self, deadline: Deadline) -> dict[str, Any]:
        """The next complete, well-formed group; bad ones are dropped and counted."""

        def fetch(remaining: float) -> dict[str, Any] | None:
            try:
                return self.link.next_group(remaining)
            except OakLinkLost as exc:
                raise self.lost(f"X_LINK error: {exc}") from exc

        return next_good(self.name, deadline, fetch, self._check_group, self.stats, "frame group")

    def _check_group(self, group: dict[str, Any]) -> str | None:
        missing = [s for s in self.streams if s not in group]
        if missing:
            return f"group lacks {missing}"
        size = (self.options.width, self.options.height)
        for name in ("color", "depth"):
            msg = group[name]
            if (msg.getWidth(), msg.getHeight()) != size:
                return f"{name} is {msg.getWidth()}x{msg.getHeight()}, expected {size[0]}x{size[1]}"
        stamps = [_ns(group[s].getTimestamp()) for s in self.streams]
        if max(stamps) - min(stamps) > self.options.sync_threshold_ms * 1e6:
            return f"streams {(max(stamps) - min(stamps)) / 1e6:.1f} ms apart"
        return None

    def _host_ns(self, ts: datetime.timedelta) -> int:
        """depthai's host-synced timestamps are on the steady clock: map them to the wall clock."""
        dai = _dai()
        return time.time_ns() - (_ns(dai.Clock.now()) - _ns(ts))

    def _capture(self, trigger: Trigger, deadline: Deadline) -> FrameSet:
        if self.link is None:
            raise self.lost("camera is not connected")
        while True:
            group = self._next_group(deadline)
            capture_ns = self._host_ns(group["color"].getTimestamp())
            # frames queued before this trigger are not its frames (free-run: older sensor frames;
            # external: frames of earlier FSIN pulses)
            if capture_ns < trigger.requested_ns - 2_000_000 and not deadline.expired():
                self.stats.stale_discarded += 1
                self._note_sequence(group["color"].getSequenceNum())
                continue
            break
        color_msg = group["color"]
        seq = color_msg.getSequenceNum()
        self._note_sequence(seq)
        frames: dict[str, Frame] = {}
        for name in self.streams:
            msg = group[name]
            image = self._image(name, msg)
            frames[name] = Frame(
                stream=name,
                image=image,
                capture_ns=self._host_ns(msg.getTimestamp()),
                sequence=msg.getSequenceNum(),
                device_ts_ns=_ns(msg.getTimestampDevice()),
            )
        frames["depth"].extra["depth_scale_m"] = 0.001
        settings = self._settings_from(color_msg)
        self._readback = settings
        extra: dict[str, Any] = {
            "depth_units": "mm",
            "aligned_to": "color",
            "sequence_gaps": self.sequence_gaps,
            "lens_position": color_msg.getLensPosition(),
        }
        if self.info is not None and self.info.baseline_m is not None:
            extra["baseline_m"] = self.info.baseline_m
        if self._adjusted:
            extra["settings_adjusted"] = {k: list(v) for k, v in self._adjusted.items()}
        if self.options.imu:
            extra["imu"] = self._imu()
        return FrameSet(
            camera=self.name,
            trigger_id=trigger.trigger_id,
            frames=frames,
            settings=settings.to_dict(),
            intrinsics=dict(self.info.intrinsics) if self.info else None,
            extra=extra,
        )

    def _note_sequence(self, seq: int) -> None:
        if self._last_seq is not None and seq > self._last_seq + 1:
            self.sequence_gaps += seq - self._last_seq - 1  # frames the device made that never reached us
        self._last_seq = seq

    def _image(self, name: str, msg: Any) -> np.ndarray:
        if name == "color":
            import cv2

            bgr = msg.getCvFrame()
            if bgr.ndim != 3 or bgr.dtype != np.uint8:
                raise ProtocolError(self.name, f"colour frame is {bgr.dtype} {bgr.shape}")
            return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        image = msg.getFrame()
        if name == "depth":
            if image.dtype != np.uint16:
                raise ProtocolError(self.name, f"depth frame is {image.dtype}, expected uint16 mm")
            return np.ascontiguousarray(image)
        return np.ascontiguousarray(image.astype(np.uint8, copy=False))

    def _imu(self) -> list[dict[str, Any]]:
        try:
            packets = self.link.imu_packets()
        except OakLinkLost as exc:
            raise self.lost(f"X_LINK error on the IMU stream: {exc}") from exc
        out = []
        for p in packets:
            a, g = p.acceleroMeter, p.gyroscope
            out.append(
                {
                    "t_ns": self._host_ns(a.getTimestamp()),
                    "accel_mps2": [a.x, a.y, a.z],
                    "gyro_rps": [g.x, g.y, g.z],
                    "sequence": a.getSequenceNum(),
                }
            )
        return out

    def grab(self, trigger: Trigger, timeout: float) -> FrameSet:
        try:
            return super().grab(trigger, timeout)
        except DeviceError:
            raise
        except RuntimeError as exc:  # depthai errors that are not link losses: name the device
            raise DeviceError(self.name, f"depthai: {exc}") from exc
