"""OpenCV cameras: UVC devices through V4L2, and recorded footage replayed through the same driver.

Sources (``source`` option):

- a device index (``0``), a node (``/dev/video2``) or a stable path (``/dev/v4l/by-id/usb-...``): a live
  camera. Its hardware id is the by-id link name; after an unplug the camera is found again by that name
  wherever it re-enumerated, never by index.
- a video file (``.mkv``, ``.avi`` ...; use a lossless codec such as FFV1 for measurement footage), an
  image sequence (``frames/%04d.png``) or a URL (``rtsp://...``): replay / network streams. Each grab
  returns the next frame; controls are not available on these.

V4L2 controls go through OpenCV's properties (values are passed raw to V4L2: exposure in 100 us units,
``auto_exposure`` 1 = manual, 3 = aperture priority) and are read back after every change; a frame set
carries the read-back values. ``SideBySideStereoCamera`` splits one frame carrying both eyes
(e.g. 2560x720) into ``left`` and ``right`` streams of the same trigger.

The only device seam is ``capture_factory(source, api_preference)`` returning a ``cv2.VideoCapture``-like
object (``isOpened/read/set/get/release``); tests pass a fake one for live devices, replay uses cv2.
"""

from __future__ import annotations

import concurrent.futures
import os
import queue
import re
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import structlog
from pydantic import BaseModel, ConfigDict, Field, field_validator

from agent import codec
from agent.drivers.base import CameraSettings, Deadline, Frame, FrameSet, Trigger
from agent.drivers.camera_common import CameraBase, monotonic_to_wall_ns, settings_differ
from agent.errors import DeviceDisconnected, DeviceError, DeviceRejected, DeviceTimeout, ProtocolError

log = structlog.get_logger("phenorig.opencv_camera")

V4L2_EXPOSURE_UNIT_US = 100.0  # V4L2_CID_EXPOSURE_ABSOLUTE counts 100 us steps
V4L2_AE_MANUAL, V4L2_AE_APERTURE_PRIORITY = 1, 3
_BACKENDS = {
    "auto": cv2.CAP_ANY,
    "v4l2": cv2.CAP_V4L2,
    "ffmpeg": cv2.CAP_FFMPEG,
    "images": cv2.CAP_IMAGES,
    "gstreamer": cv2.CAP_GSTREAMER,
}


class OpenCVCameraOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    source: int | str = Field(
        description="index, /dev node, /dev/v4l/by-id path, video file, image pattern or URL"
    )
    hardware_id: str | None = Field(default=None, description="by-id link name to (re)open the camera by")
    backend: Literal["auto", "v4l2", "ffmpeg", "images", "gstreamer"] = "auto"
    width: int | None = Field(default=None, ge=16, le=8192)
    height: int | None = Field(default=None, ge=16, le=8192)
    fps: float | None = Field(default=None, gt=0, le=1000)
    fourcc: str | None = Field(default=None, description="pixel format, e.g. MJPG for 2560x720 at 30 fps")
    exposure_us: float | None = Field(default=None, ge=1, le=10_000_000)
    gain: float | None = Field(default=None, ge=0, le=10_000)
    white_balance_k: float | None = Field(default=None, ge=1000, le=15000)
    auto_exposure: bool | None = None
    auto_white_balance: bool | None = None
    focus: float | None = Field(default=None, ge=0, description="V4L2 focus_absolute")
    trigger_mode: Literal["free_run", "software", "external"] = "software"
    buffer_size: int = Field(default=1, ge=1, le=32)
    max_stale_frames: int = Field(
        default=16, ge=0, le=1000, description="buffered frames discarded per grab at most"
    )
    loop: bool = Field(default=False, description="replay: start again at the end of the recording")
    settings_tolerance: float = Field(default=0.05, ge=0, le=1)
    dev_dir: str = Field(default="/dev", description="where device nodes live (tests point it elsewhere)")
    by_id_dir: str | None = Field(default=None, description="stable links; default <dev_dir>/v4l/by-id")

    def by_id_path(self) -> str:
        return self.by_id_dir or str(Path(self.dev_dir) / "v4l" / "by-id")

    @field_validator("fourcc")
    @classmethod
    def _four_chars(cls, value: str | None) -> str | None:
        if value is not None and len(value) != 4:
            raise ValueError("fourcc must be exactly 4 characters")
        return value


class DaemonWorker:
    """One daemon thread running submitted calls in order. A read stuck in a dead device must neither
    block later reads (a fresh worker replaces it) nor keep the agent from exiting (daemon thread,
    unlike ThreadPoolExecutor's workers, which the interpreter joins at exit)."""

    def __init__(self, name: str):
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        threading.Thread(target=self._run, name=name, daemon=True).start()

    def submit(self, fn: Callable[[], Any]) -> concurrent.futures.Future:
        future: concurrent.futures.Future = concurrent.futures.Future()
        self._jobs.put((future, fn))
        return future

    def shutdown(self) -> None:
        self._jobs.put(None)

    def _run(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            future, fn = job
            if not future.set_running_or_notify_cancel():
                continue
            try:
                future.set_result(fn())
            except BaseException as exc:  # handed to the waiting grab
                future.set_exception(exc)


def classify_source(source: int | str, dev_dir: str = "/dev") -> str:
    """'device' (a V4L2 camera), 'url' (network stream), 'images' (pattern) or 'file' (recording)."""
    if isinstance(source, int) or re.fullmatch(r"\d+", str(source)):
        return "device"
    text = str(source)
    if text.startswith("/dev/") or text.startswith(str(Path(dev_dir)) + "/"):
        return "device"
    if "://" in text:
        return "url"
    if "%" in text:
        return "images"
    return "file"


def find_by_id(by_id_dir: str, node: str) -> str | None:
    """The by-id link name that points at a /dev/videoN node (the camera's stable hardware id)."""
    root = Path(by_id_dir)
    if not root.is_dir():
        return None
    target = os.path.realpath(node)
    for link in sorted(root.iterdir()):
        if os.path.realpath(link) == target:
            return link.name
    return None


class OpenCVCamera(CameraBase):
    """A colour camera behind cv2.VideoCapture (live UVC device or replayed footage)."""

    kind = "opencv.uvc"
    Options = OpenCVCameraOptions
    streams: tuple[str, ...] = ("color",)

    def __init__(
        self,
        name: str,
        options: OpenCVCameraOptions,
        ctx: Any = None,
        capture_factory: Callable[[Any, int], Any] | None = None,
    ):
        super().__init__(name, options, ctx)
        self.capture_factory = capture_factory or cv2.VideoCapture
        self.source_kind = classify_source(options.source, options.dev_dir)
        self.live = self.source_kind == "device"
        self._cap: Any = None
        self._reader: DaemonWorker | None = None  # started at the first read
        self._pending: concurrent.futures.Future | None = None  # a read that outlived its grab
        self._sequence = 0
        self._adjusted: dict[str, Any] = {}
        self.node: str | None = None

    # connection ---------------------------------------------------------------------------------
    def _device_node(self) -> str:
        """Where the camera is now: the by-id link of its hardware id once known, else the source."""
        if self.hardware_id is not None:
            link = Path(self.options.by_id_path()) / self.hardware_id
            if not link.exists():
                raise DeviceDisconnected(
                    self.name, f"no camera {self.hardware_id} in {self.options.by_id_path()}"
                )
            return os.path.realpath(link)
        if self._open:  # reopening without a stable id could pick up a different camera
            raise DeviceDisconnected(self.name, "cannot reopen: the camera has no by-id hardware id")
        source = str(self.options.source)
        if re.fullmatch(r"\d+", source):
            return str(Path(self.options.dev_dir) / f"video{source}")
        return os.path.realpath(source)

    def _connect(self) -> None:
        if self.live:
            if self.hardware_id is None and str(self.options.source).startswith(self.options.by_id_path()):
                self.hardware_id = Path(str(self.options.source)).name
            node = self._device_node()
            if self.hardware_id is None:
                self.hardware_id = find_by_id(self.options.by_id_path(), node)
                if self.hardware_id is None:
                    log.warning(
                        "camera has no by-id link; it cannot be reopened after an unplug",
                        device=self.name,
                        node=node,
                    )
            api = _BACKENDS["v4l2" if self.options.backend == "auto" else self.options.backend]
            target: Any = node
        else:
            target = str(self.options.source)
            if self.source_kind != "url":
                target = str(Path(target).expanduser())
                if self.source_kind == "file" and not Path(target).is_file():
                    raise DeviceError(self.name, f"recording {target} does not exist")
            api = _BACKENDS[
                "images"
                if self.source_kind == "images" and self.options.backend == "auto"
                else self.options.backend
            ]
            if self.options.backend == "auto" and self.source_kind in ("file", "url"):
                api = cv2.CAP_FFMPEG
            self.hardware_id = self.hardware_id or f"{self.source_kind}:{target}"
            node = target
        cap = self.capture_factory(target, api)
        if cap is None or not cap.isOpened():
            raise DeviceDisconnected(self.name, f"cannot open {node}")
        self._cap = cap
        self._pending = None
        self.node = node
        if self.live:
            cap.set(cv2.CAP_PROP_BUFFERSIZE, self.options.buffer_size)
            if self.options.focus is not None:  # fixed focus: autofocus off first, as V4L2 requires
                if not (
                    cap.set(cv2.CAP_PROP_AUTOFOCUS, 0) and cap.set(cv2.CAP_PROP_FOCUS, self.options.focus)
                ):
                    raise DeviceRejected(self.name, f"device rejected focus = {self.options.focus}")

    def _disconnect(self) -> None:
        if self._pending is not None and not self._pending.done():
            # a read is stuck in the dead device: abandon that worker, later reads get a fresh one
            self._reader.shutdown()
            self._reader = None
        self._pending = None
        cap, self._cap = self._cap, None
        if cap is not None:
            try:
                cap.release()
            except Exception as exc:  # a vanished device may fail to release; it is gone either way
                log.warning("release failed", device=self.name, error=str(exc))

    def close(self) -> None:
        super().close()
        if self._reader is not None:
            self._reader.shutdown()
            self._reader = None

    # settings -----------------------------------------------------------------------------------
    def _initial_settings(self) -> CameraSettings:
        o = self.options
        return CameraSettings(
            width=o.width,
            height=o.height,
            fps=o.fps,
            exposure_us=o.exposure_us,
            gain=o.gain,
            white_balance_k=o.white_balance_k,
            auto_exposure=o.auto_exposure,
            auto_white_balance=o.auto_white_balance,
            trigger_mode=o.trigger_mode,
        )

    def _property_plan(self, s: CameraSettings) -> list[tuple[str, int, float]]:
        """(field, property, raw value) in the order V4L2 needs them (auto off before manual values)."""
        plan: list[tuple[str, int, float]] = []
        if self.options.fourcc and (s.width or s.height):
            plan.append(("fourcc", cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*self.options.fourcc)))
        if s.width is not None:
            plan.append(("width", cv2.CAP_PROP_FRAME_WIDTH, s.width))
        if s.height is not None:
            plan.append(("height", cv2.CAP_PROP_FRAME_HEIGHT, s.height))
        if s.fps is not None:
            plan.append(("fps", cv2.CAP_PROP_FPS, s.fps))
        auto_exposure = s.auto_exposure if s.auto_exposure is not None else (False if s.exposure_us else None)
        if auto_exposure is not None:
            plan.append(
                (
                    "auto_exposure",
                    cv2.CAP_PROP_AUTO_EXPOSURE,
                    V4L2_AE_APERTURE_PRIORITY if auto_exposure else V4L2_AE_MANUAL,
                )
            )
        if s.exposure_us is not None:
            plan.append(("exposure_us", cv2.CAP_PROP_EXPOSURE, s.exposure_us / V4L2_EXPOSURE_UNIT_US))
        if s.gain is not None:
            plan.append(("gain", cv2.CAP_PROP_GAIN, s.gain))
        auto_wb = (
            s.auto_white_balance
            if s.auto_white_balance is not None
            else (False if s.white_balance_k else None)
        )
        if auto_wb is not None:
            plan.append(("auto_white_balance", cv2.CAP_PROP_AUTO_WB, 1 if auto_wb else 0))
        if s.white_balance_k is not None:
            plan.append(("white_balance_k", cv2.CAP_PROP_WB_TEMPERATURE, s.white_balance_k))
        return plan

    def _read_back(self) -> CameraSettings:
        cap = self._cap
        if cap is None:
            return CameraSettings(trigger_mode=self.options.trigger_mode)
        width, height = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        out = CameraSettings(
            width=width or None,
            height=height or None,
            fps=fps if fps > 0 else None,
            trigger_mode=self._readback.trigger_mode or self.options.trigger_mode,
        )
        if not self.live:
            return out
        ae = cap.get(cv2.CAP_PROP_AUTO_EXPOSURE)
        out.auto_exposure = None if ae < 0 else ae != V4L2_AE_MANUAL
        exposure = cap.get(cv2.CAP_PROP_EXPOSURE)
        out.exposure_us = exposure * V4L2_EXPOSURE_UNIT_US if exposure > 0 else None
        gain = cap.get(cv2.CAP_PROP_GAIN)
        out.gain = gain if gain >= 0 else None
        awb = cap.get(cv2.CAP_PROP_AUTO_WB)
        out.auto_white_balance = None if awb < 0 else bool(awb)
        wb = cap.get(cv2.CAP_PROP_WB_TEMPERATURE)
        out.white_balance_k = wb if wb > 0 else None
        return out

    def focus(self) -> float | None:
        value = self._cap.get(cv2.CAP_PROP_FOCUS) if self._cap is not None else -1
        return value if value >= 0 else None

    def _apply(self, settings: CameraSettings) -> CameraSettings:
        cap = self._cap
        if cap is None:
            raise DeviceDisconnected(self.name, "camera is not connected")
        before = self._read_back()
        plan = self._property_plan(settings)
        if plan and not self.live and any(f not in ("width", "height", "fps", "fourcc") for f, _, _ in plan):
            raise DeviceRejected(self.name, f"a {self.source_kind} source has no camera controls")
        if not self.live and plan:
            # replayed footage has the size it was recorded with: accept only a request that matches it
            mismatch = settings_differ(
                CameraSettings(width=settings.width, height=settings.height), before, 0
            )
            if mismatch:
                raise DeviceRejected(
                    self.name, f"recording is {before.width}x{before.height}, asked {mismatch}"
                )
            plan = []
        done: list[tuple[str, int, float]] = []
        for field_name, prop, value in plan:
            if not cap.set(prop, value):
                self._restore(done, before)
                raise DeviceRejected(self.name, f"device rejected {field_name} = {value}")
            done.append((field_name, prop, value))
        after = self._read_back()
        if settings.trigger_mode is not None:
            after.trigger_mode = settings.trigger_mode
        # a wrong frame size would change the streams: refuse it; controls may be clamped by the device
        size_wrong = settings_differ(CameraSettings(width=settings.width, height=settings.height), after, 0)
        if size_wrong:
            self._restore(done, before)
            raise DeviceRejected(self.name, f"device cannot deliver the frame size: {size_wrong}")
        adjusted = settings_differ(
            CameraSettings(
                exposure_us=settings.exposure_us,
                gain=settings.gain,
                white_balance_k=settings.white_balance_k,
                fps=settings.fps,
            ),
            after,
            self.options.settings_tolerance,
        )
        if adjusted:
            log.warning("device adjusted settings", device=self.name, adjusted=adjusted)
        self._adjusted = adjusted
        return after

    def _restore(self, done: list[tuple[str, int, float]], before: CameraSettings) -> None:
        """Undo a half-applied configure() so a rejected request changes nothing."""
        previous = {f: v for f, _, v in self._property_plan(before)}
        for field_name, prop, _ in reversed(done):
            if field_name in previous:
                self._cap.set(prop, previous[field_name])

    # capture ------------------------------------------------------------------------------------
    def _read(self, deadline: Deadline) -> tuple[bool, Any, int, int | None]:
        """One cap.read() bounded by the deadline: (ok, image, host wall ns, device monotonic ns)."""
        cap = self._cap
        future = self._pending
        if future is None:

            def read_once():
                ok, image = cap.read()
                host_ns = time.time_ns()
                device_ns = None
                if self.live:
                    pos_ms = cap.get(cv2.CAP_PROP_POS_MSEC)  # V4L2 buffer timestamp, CLOCK_MONOTONIC
                    device_ns = int(pos_ms * 1e6) if pos_ms and pos_ms > 0 else None
                return ok, image, host_ns, device_ns

            if self._reader is None:
                self._reader = DaemonWorker(f"cam-{self.name}")
            future = self._reader.submit(read_once)
        try:
            result = future.result(timeout=max(deadline.remaining(), 0.0))
        except concurrent.futures.TimeoutError:
            self._pending = future  # the next grab collects it (and, live, discards it as stale)
            raise DeviceTimeout(self.name, f"no frame within {deadline.seconds:.2f} s") from None
        except Exception as exc:
            self._pending = None
            raise self.lost(f"read failed: {exc}") from exc
        self._pending = None
        return result

    def _node_present(self) -> bool:
        if self.hardware_id is not None and self.live:
            return (Path(self.options.by_id_path()) / self.hardware_id).exists()
        return self.node is None or Path(self.node).exists()

    def _check_image(self, image: Any) -> str | None:
        if not isinstance(image, np.ndarray) or image.size == 0:
            return "empty frame"
        if image.dtype != np.uint8 or image.ndim not in (2, 3):
            return f"unexpected frame {image.dtype} {image.shape}"
        s = self._readback
        if self.live and s.width and s.height and image.shape[:2] != (s.height, s.width):
            return f"frame is {image.shape[1]}x{image.shape[0]}, camera set to {s.width}x{s.height}"
        return None

    def _next_image(self, trigger: Trigger, deadline: Deadline) -> tuple[np.ndarray, int, int | None]:
        """The first good frame taken after both the trigger and the last settings change."""
        frame_period_ns = int(1e9 / self._readback.fps) if self._readback.fps else 0
        not_before = 0
        if self.live and self._readback.trigger_mode != "free_run":
            not_before = max(trigger.requested_ns, self.settings_applied_ns + frame_period_ns)
        elif self.live:
            not_before = self.settings_applied_ns + frame_period_ns
        stale = bad = 0
        last_problem = None
        while True:
            if deadline.expired():
                if bad:
                    raise ProtocolError(self.name, f"{bad} bad frames and no good one: {last_problem}")
                raise DeviceTimeout(self.name, f"no frame within {deadline.seconds:.2f} s")
            try:
                ok, image, host_ns, device_ns = self._read(deadline)
            except DeviceTimeout:
                if bad:  # the stream is alive but broken: say so rather than "no frame"
                    raise ProtocolError(
                        self.name, f"{bad} bad frames and no good one: {last_problem}"
                    ) from None
                raise
            if not ok:
                if self.live and not self._node_present():
                    raise self.lost(f"camera {self.hardware_id or self.node} vanished")
                if self.source_kind == "url":  # the stream broke: reopen the URL at the next grab
                    raise self.lost(f"network stream {self.options.source} stopped delivering frames")
                if not self.live:
                    if self.options.loop and self._sequence > 0:
                        self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                        continue
                    raise DeviceError(self.name, f"end of recording after {self._sequence} frames")
                time.sleep(min(0.005, deadline.remaining()))
                continue
            capture_ns = host_ns
            if device_ns is not None:
                mapped = monotonic_to_wall_ns(device_ns)
                if abs(mapped - host_ns) < 2_000_000_000:  # ignore drivers that report another clock
                    capture_ns = mapped
            problem = self._check_image(image)
            if problem is not None:
                bad += 1
                self.stats.bad_frames += 1
                last_problem = problem
                if bad == 1:  # once per grab: a broken stream would flood the log
                    log.warning("bad frame dropped", device=self.name, problem=problem)
                continue
            if capture_ns < not_before and stale < self.options.max_stale_frames:
                stale += 1
                self.stats.stale_discarded += 1
                continue
            return image, capture_ns, device_ns

    def _capture(self, trigger: Trigger, deadline: Deadline) -> FrameSet:
        if self._cap is None:
            raise self.lost("camera is not connected")
        image, capture_ns, device_ns = self._next_image(trigger, deadline)
        # converted straight into a grab buffer: the raw encoding sends that memory without a copy
        rgb = codec.grab_buffer((image.shape[0], image.shape[1], 3), np.uint8)
        code = cv2.COLOR_GRAY2RGB if image.ndim == 2 else cv2.COLOR_BGR2RGB
        image = cv2.cvtColor(image, code, dst=rgb)
        self._sequence += 1
        settings = self._read_back() if self.live else self._readback
        self._readback = settings
        extra: dict[str, Any] = {"source": self.source_kind}
        if self.live and self.options.focus is not None:
            extra["focus"] = self.focus()  # read back: V4L2 may clamp or step the lens position
        if self._adjusted:
            extra["settings_adjusted"] = {k: list(v) for k, v in self._adjusted.items()}
        return self._frameset(trigger, image, capture_ns, device_ns, settings, extra)

    def _frameset(
        self,
        trigger: Trigger,
        image: np.ndarray,
        capture_ns: int,
        device_ns: int | None,
        settings: CameraSettings,
        extra: dict[str, Any],
    ) -> FrameSet:
        frame = Frame(
            stream="color",
            image=image,
            capture_ns=capture_ns,
            sequence=self._sequence,
            device_ts_ns=device_ns,
        )
        return FrameSet(
            camera=self.name,
            trigger_id=trigger.trigger_id,
            frames={"color": frame},
            settings=settings.to_dict(),
            extra=extra,
        )


class SideBySideStereoOptions(OpenCVCameraOptions):
    model_config = ConfigDict(extra="forbid")
    eye_order: Literal["left_right", "right_left"] = "left_right"
    baseline_mm: float | None = Field(default=None, gt=0, le=10_000)
    calibration: str | None = Field(default=None, description="stereo calibration JSON (host.calibration)")


class SideBySideStereoCamera(OpenCVCamera):
    """A binocular USB camera delivering both eyes in one frame: split into left and right."""

    kind = "opencv.sbs_stereo"
    Options = SideBySideStereoOptions
    streams = ("left", "right")

    def _check_image(self, image: Any) -> str | None:
        problem = super()._check_image(image)
        if problem is None and image.shape[1] % 2:
            problem = f"side-by-side frame width {image.shape[1]} is odd"
        return problem

    def _frameset(
        self,
        trigger: Trigger,
        image: np.ndarray,
        capture_ns: int,
        device_ns: int | None,
        settings: CameraSettings,
        extra: dict[str, Any],
    ) -> FrameSet:
        half = image.shape[1] // 2
        first, second = np.ascontiguousarray(image[:, :half]), np.ascontiguousarray(image[:, half:])
        left, right = (first, second) if self.options.eye_order == "left_right" else (second, first)
        frames = {
            stream: Frame(
                stream=stream,
                image=eye,
                capture_ns=capture_ns,
                sequence=self._sequence,
                device_ts_ns=device_ns,
            )
            for stream, eye in (("left", left), ("right", right))
        }
        per_eye = settings.to_dict()
        if "width" in per_eye:
            per_eye["eye_width"] = per_eye["width"] // 2
        intrinsics = self._calibration()
        if self.options.baseline_mm is not None:
            extra["baseline_mm"] = self.options.baseline_mm
        return FrameSet(
            camera=self.name,
            trigger_id=trigger.trigger_id,
            frames=frames,
            settings=per_eye,
            intrinsics=intrinsics,
            extra=extra,
        )

    def _calibration(self) -> dict[str, Any] | None:
        if self.options.calibration is None:
            return None
        if not hasattr(self, "_calibration_cache"):
            import json

            path = Path(self.options.calibration).expanduser()
            try:
                self._calibration_cache = json.loads(path.read_text())
            except (OSError, ValueError) as exc:
                raise DeviceError(self.name, f"cannot read stereo calibration {path}: {exc}") from exc
        return self._calibration_cache
