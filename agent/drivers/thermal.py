"""Thermal cameras as temperature arrays (float32 degC, stream ``thermal``) plus a false-colour preview
(RGB uint8, stream ``preview``).

- ``Y16ThermalCamera`` (``thermal.y16``): UVC radiometric sources (Lepton boards such as PureThermal
  report centi-kelvin in Y16) through ``cv2.VideoCapture`` with RGB conversion off. The device seam is
  ``capture_factory(source, api_preference)``; tests pass a fake.
- ``FolderThermalCamera`` (``thermal.folder``): vendor tools that write one temperature matrix file per
  capture (text/CSV, ``.npy``) into a folder. Each trigger waits for the first new, fully written file;
  files that appeared before the trigger are stale and discarded (counted), never paired with it.
- ``FlirJpegThermalCamera`` (``thermal.flir_jpeg``): the same folder watch for FLIR radiometric JPEGs,
  decoded by :mod:`agent.drivers.flir` with per-session overrides of the object parameters.
"""

from __future__ import annotations

import io
import os
import shlex
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import structlog
from pydantic import BaseModel, ConfigDict, Field

from agent.drivers.base import CameraSettings, Deadline, Frame, FrameSet, Trigger
from agent.drivers.camera_common import CameraBase, monotonic_to_wall_ns
from agent.drivers.flir import FlirParams, read_flir_jpeg
from agent.errors import DeviceDisconnected, DeviceRejected, DeviceTimeout, ProtocolError

log = structlog.get_logger("phenorig.thermal")

KELVIN = 273.15
PLAUSIBLE_C = (-60.0, 650.0)  # outside this a "temperature" is a decoding fault, not a scene
_BACKENDS = {"auto": cv2.CAP_ANY, "v4l2": cv2.CAP_V4L2}


def false_colour(temperature: np.ndarray, span_c: tuple[float, float] | None = None) -> np.ndarray:
    """RGB uint8 rendering (inferno) of a temperature image; ``span_c`` fixes the scale, else 2-98 %."""
    finite = temperature[np.isfinite(temperature)]
    if span_c is not None:
        lo, hi = span_c
    elif finite.size:
        lo, hi = (float(v) for v in np.percentile(finite, [2, 98]))
    else:
        lo, hi = 0.0, 1.0
    scaled = np.clip((np.nan_to_num(temperature, nan=lo) - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
    bgr = cv2.applyColorMap((scaled * 255.0).astype(np.uint8), cv2.COLORMAP_INFERNO)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def check_plausible(device: str, temperature: np.ndarray) -> None:
    """Refuse frames that cannot be temperatures (wrong unit/scale, garbage, all the same value)."""
    finite = np.isfinite(temperature)
    if not finite.any():
        raise ProtocolError(device, "thermal frame has no finite values")
    lo, hi = float(np.min(temperature[finite])), float(np.max(temperature[finite]))
    if lo < PLAUSIBLE_C[0] or hi > PLAUSIBLE_C[1]:
        raise ProtocolError(
            device,
            f"thermal frame spans {lo:.1f}..{hi:.1f} degC, outside "
            f"{PLAUSIBLE_C[0]:.0f}..{PLAUSIBLE_C[1]:.0f}: wrong units or a corrupt frame",
        )


def thermal_frameset(
    camera: CameraBase,
    trigger: Trigger,
    temperature: np.ndarray,
    capture_ns: int,
    sequence: int,
    *,
    preview: bool,
    span_c: tuple[float, float] | None,
    extra: dict[str, Any] | None = None,
    frame_extra: dict[str, Any] | None = None,
) -> FrameSet:
    temperature = np.ascontiguousarray(temperature, dtype=np.float32)
    finite = temperature[np.isfinite(temperature)]
    stats = {
        "units": "degC",
        "min_c": float(finite.min()),
        "max_c": float(finite.max()),
        "mean_c": float(finite.mean()),
        **(frame_extra or {}),
    }
    frames = {
        "thermal": Frame(
            stream="thermal", image=temperature, capture_ns=capture_ns, sequence=sequence, extra=stats
        )
    }
    if preview:
        frames["preview"] = Frame(
            stream="preview",
            image=false_colour(temperature, span_c),
            capture_ns=capture_ns,
            sequence=sequence,
            extra={
                "preview_of": "thermal",
                "palette": "inferno",
                "span_c": list(span_c) if span_c else [stats["min_c"], stats["max_c"]],
            },
        )
    return FrameSet(
        camera=camera.name,
        trigger_id=trigger.trigger_id,
        frames=frames,
        settings=camera.settings().to_dict(),
        extra=dict(extra or {}),
    )


# ----------------------------------------------------------------------------------------------- Y16


class Y16ThermalCameraOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    source: int | str = Field(description="device index, /dev node or /dev/v4l/by-id path")
    hardware_id: str | None = Field(
        default=None, description="stable id (by-id path) to reopen the camera by"
    )
    backend: Literal["auto", "v4l2"] = "v4l2"
    width: int = Field(default=160, ge=8, le=4096)
    height: int = Field(default=120, ge=8, le=4096)
    fps: float | None = Field(default=None, gt=0, le=120)
    telemetry_rows: int = Field(
        default=0, ge=0, le=8, description="rows of telemetry after the image (Lepton)"
    )
    scale: float = Field(default=0.01, gt=0, description="kelvin per count (0.01 = centi-kelvin)")
    offset_k: float = Field(default=0.0, description="kelvin added after scaling")
    flush_frames: int = Field(default=2, ge=0, le=30, description="buffered frames dropped before a grab")
    preview: bool = True
    preview_span_c: tuple[float, float] | None = None


class Y16ThermalCamera(CameraBase):
    """UVC radiometric Y16 thermal camera (e.g. FLIR Lepton on a PureThermal board)."""

    kind = "thermal.y16"
    Options = Y16ThermalCameraOptions
    streams = ("thermal", "preview")

    def __init__(
        self,
        name: str,
        options: Y16ThermalCameraOptions,
        ctx: Any = None,
        capture_factory: Callable[..., Any] | None = None,
    ):
        super().__init__(name, options, ctx)
        self.capture_factory = capture_factory or cv2.VideoCapture
        self._cap = None
        self._sequence = 0

    def _connect(self) -> None:
        target = (
            self.hardware_id
            if self.hardware_id and str(self.hardware_id).startswith("/")
            else self.options.source
        )
        cap = self.capture_factory(target, _BACKENDS[self.options.backend])
        if cap is None or not cap.isOpened():
            raise DeviceDisconnected(self.name, f"cannot open thermal camera {target!r}")
        # raw 16-bit samples: without these OpenCV hands back an 8-bit colour picture, not temperatures
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*"Y16 "))
        cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.options.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.options.height + self.options.telemetry_rows)
        if self.options.fps:
            cap.set(cv2.CAP_PROP_FPS, self.options.fps)
        if cap.get(cv2.CAP_PROP_CONVERT_RGB) not in (0, 0.0, -1, -1.0):
            cap.release()
            raise DeviceRejected(
                self.name,
                "the backend refuses to switch off RGB conversion: no radiometric data would reach us",
            )
        self._cap = cap
        if self.hardware_id is None:
            self.hardware_id = (
                str(self.options.source)
                if str(self.options.source).startswith("/")
                else f"v4l:{self.options.source}"
            )

    def _disconnect(self) -> None:
        cap, self._cap = self._cap, None
        if cap is not None:
            try:
                cap.release()
            except Exception:  # release on a vanished device may fail; it is gone either way
                pass

    def _apply(self, settings: CameraSettings) -> CameraSettings:
        cap = self._cap
        for key in ("exposure_us", "gain", "white_balance_k", "auto_exposure", "auto_white_balance"):
            if getattr(settings, key) is not None:
                raise DeviceRejected(self.name, f"{key} cannot be set on a radiometric thermal camera")
        if settings.trigger_mode not in (None, "free_run", "software"):
            raise DeviceRejected(self.name, f"trigger mode {settings.trigger_mode} not supported over UVC")
        if settings.width is not None or settings.height is not None:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, settings.width or self.options.width)
            cap.set(
                cv2.CAP_PROP_FRAME_HEIGHT,
                (settings.height or self.options.height) + self.options.telemetry_rows,
            )
        if settings.fps is not None:
            cap.set(cv2.CAP_PROP_FPS, settings.fps)
        width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) or self.options.width
        height = (
            int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) or self.options.height + self.options.telemetry_rows
        ) - self.options.telemetry_rows
        fps = float(cap.get(cv2.CAP_PROP_FPS)) or None
        if (
            settings.width is not None
            and settings.width != width
            or settings.height is not None
            and settings.height != height
        ):
            raise DeviceRejected(
                self.name, f"asked {settings.width}x{settings.height}, camera runs {width}x{height}"
            )
        return CameraSettings(width=width, height=height, fps=fps, trigger_mode="software")

    def _to_counts(self, frame: np.ndarray) -> np.ndarray:
        opts = self.options
        rows = opts.height + opts.telemetry_rows
        if frame.dtype == np.uint16 and frame.ndim == 2:
            counts = frame
        elif frame.dtype == np.uint8 and frame.size == 2 * opts.width * rows:
            counts = np.frombuffer(frame.tobytes(), dtype="<u2").reshape(rows, opts.width)  # V4L2 raw buffer
        elif frame.ndim == 3:
            raise ProtocolError(
                self.name,
                f"got a {frame.shape} colour frame: RGB conversion is on, the camera is not delivering Y16",
            )
        else:
            raise ProtocolError(
                self.name, f"unexpected frame {frame.dtype} {frame.shape} for Y16 {opts.width}x{rows}"
            )
        if counts.shape != (rows, opts.width):
            raise ProtocolError(
                self.name, f"frame is {counts.shape[1]}x{counts.shape[0]}, expected {opts.width}x{rows}"
            )
        return counts[: opts.height]

    def _capture(self, trigger: Trigger, deadline: Deadline) -> FrameSet:
        cap = self._cap
        # frames buffered since the last grab predate this trigger
        for _ in range(self.options.flush_frames):
            if deadline.expired():
                break
            try:
                if cap.grab():
                    self.stats.stale_discarded += 1
            except Exception as exc:
                raise DeviceDisconnected(self.name, f"read failed: {exc}") from exc
        while True:
            try:
                ok, frame = cap.read()
            except Exception as exc:
                raise DeviceDisconnected(self.name, f"read failed: {exc}") from exc
            if ok and frame is not None:
                break
            if not cap.isOpened():
                raise DeviceDisconnected(self.name, "thermal camera vanished")
            if deadline.expired():
                raise DeviceTimeout(self.name, f"no frame within {deadline.seconds:.2f} s")
            time.sleep(0.005)
        capture_ns = time.time_ns()
        try:
            pos_ms = float(cap.get(cv2.CAP_PROP_POS_MSEC))
        except Exception:
            pos_ms = 0.0
        if pos_ms > 0:  # V4L2 buffer timestamp, CLOCK_MONOTONIC
            mapped = monotonic_to_wall_ns(int(pos_ms * 1e6))
            if abs(mapped - capture_ns) < 5_000_000_000:
                capture_ns = mapped
        try:
            counts = self._to_counts(frame)
        except ProtocolError:
            self.stats.bad_frames += 1
            raise
        if not counts.any():
            self.stats.bad_frames += 1
            raise ProtocolError(self.name, "all-zero frame (sensor not ready or FFC in progress)")
        temperature = counts.astype(np.float32) * np.float32(self.options.scale) + np.float32(
            self.options.offset_k - KELVIN
        )
        try:
            check_plausible(self.name, temperature)
        except ProtocolError:
            self.stats.bad_frames += 1
            raise
        self._sequence += 1
        return thermal_frameset(
            self,
            trigger,
            temperature,
            capture_ns,
            self._sequence,
            preview=self.options.preview,
            span_c=self.options.preview_span_c,
            frame_extra={"raw_scale_k": self.options.scale, "raw_offset_k": self.options.offset_k},
        )


# -------------------------------------------------------------------------------------- folder watch


class FolderThermalCameraOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    folder: str = Field(description="folder the vendor tool writes one file per capture into")
    pattern: str = Field(default="*.txt", description="glob of capture files (.txt/.csv/.tsv/.npy)")
    units: Literal["c", "k"] = "c"
    width: int | None = Field(default=None, ge=8, le=8192, description="expected width (checked)")
    height: int | None = Field(default=None, ge=8, le=8192, description="expected height (checked)")
    settle_s: float = Field(default=0.2, ge=0, le=10, description="file size must be stable this long")
    poll_s: float = Field(default=0.02, gt=0, le=1)
    trigger_command: list[str] | str | None = Field(
        default=None, description="command that makes the vendor tool capture; {trigger_id} is substituted"
    )
    command_timeout_s: float = Field(default=10.0, gt=0, le=300)
    hardware_id: str | None = None
    preview: bool = True
    preview_span_c: tuple[float, float] | None = None


class FolderThermalCamera(CameraBase):
    """A thermal camera whose vendor tool writes a temperature matrix file per capture."""

    kind = "thermal.folder"
    Options = FolderThermalCameraOptions
    streams = ("thermal", "preview")

    def __init__(self, name: str, options: FolderThermalCameraOptions, ctx: Any = None):
        super().__init__(name, options, ctx)
        self.folder = Path(options.folder).expanduser()
        self._seen: set[str] = set()
        self._sequence = 0

    # connection = the folder is there and readable
    def _connect(self) -> None:
        if not self.folder.is_dir():
            raise DeviceDisconnected(self.name, f"capture folder {self.folder} does not exist")
        if not os.access(self.folder, os.R_OK | os.X_OK):
            raise DeviceDisconnected(self.name, f"capture folder {self.folder} is not readable")
        if self.hardware_id is None:
            self.hardware_id = f"folder:{self.folder.resolve()}"
        if not self._seen:  # files already there at open belong to earlier sessions
            self._seen = {p.name for p in self._listing()}

    def _disconnect(self) -> None:
        pass

    def _apply(self, settings: CameraSettings) -> CameraSettings:
        for key in ("exposure_us", "gain", "white_balance_k", "auto_exposure", "auto_white_balance", "fps"):
            if getattr(settings, key) is not None:
                raise DeviceRejected(self.name, f"{key} is set in the vendor tool, not through this driver")
        if settings.trigger_mode not in (None, "software", "external"):
            raise DeviceRejected(self.name, f"trigger mode {settings.trigger_mode} not supported")
        current = self.settings()
        width = settings.width or current.width or self.options.width
        height = settings.height or current.height or self.options.height
        return CameraSettings(
            width=width,
            height=height,
            trigger_mode=settings.trigger_mode
            or current.trigger_mode
            or ("software" if self.options.trigger_command else "external"),
        )

    def _listing(self) -> list[Path]:
        try:
            return sorted(p for p in self.folder.glob(self.options.pattern) if p.is_file())
        except OSError as exc:
            raise DeviceDisconnected(self.name, f"capture folder unreadable: {exc}") from exc

    def _fire(self, trigger: Trigger, deadline: Deadline) -> None:
        command = self.options.trigger_command
        if not command:
            return
        argv = shlex.split(command) if isinstance(command, str) else list(command)
        argv = [a.replace("{trigger_id}", trigger.trigger_id) for a in argv]
        try:
            done = subprocess.run(
                argv,
                capture_output=True,
                timeout=min(self.options.command_timeout_s, max(deadline.remaining(), 0.01)),
            )
        except subprocess.TimeoutExpired as exc:
            raise DeviceTimeout(self.name, f"trigger command did not finish: {argv[0]}") from exc
        except OSError as exc:
            raise DeviceDisconnected(self.name, f"trigger command cannot run: {exc}") from exc
        if done.returncode != 0:
            raise DeviceRejected(
                self.name,
                f"trigger command exited {done.returncode}: "
                f"{done.stderr.decode(errors='replace').strip()[:200]}",
                code=done.returncode,
            )

    def _wait_for_new_file(self, deadline: Deadline) -> Path:
        sizes: dict[str, tuple[int, float]] = {}
        while True:
            if not self.folder.is_dir():
                raise DeviceDisconnected(self.name, f"capture folder {self.folder} vanished")
            fresh = [p for p in self._listing() if p.name not in self._seen]
            now = time.monotonic()
            for path in sorted(fresh, key=lambda p: (p.stat().st_mtime_ns, p.name)):
                try:
                    size = path.stat().st_size
                except FileNotFoundError:
                    continue
                first = sizes.get(path.name)
                if first is None or first[0] != size:
                    sizes[path.name] = (size, now)
                elif size > 0 and now - first[1] >= self.options.settle_s:
                    return path
                break  # pair strictly in arrival order: wait for the oldest new file to settle
            if deadline.expired():
                pending = ", ".join(sorted(sizes)) or "none"
                raise DeviceTimeout(
                    self.name,
                    f"no complete capture file within {deadline.seconds:.2f} s (new files seen: {pending})",
                )
            time.sleep(self.options.poll_s)

    def _read_matrix(self, path: Path) -> np.ndarray:
        if path.suffix.lower() == ".npy":
            data = np.load(path, allow_pickle=False)
        else:
            text = path.read_text(encoding="utf-8", errors="replace")
            first = text.strip().splitlines()[0] if text.strip() else ""
            if ";" in first:  # European CSV: ';' separates, ',' is the decimal mark
                text = text.replace(",", ".").replace(";", " ")
            elif "\t" not in first and "," in first:
                text = text.replace(",", " ")
            data = np.loadtxt(io.StringIO(text.replace("\t", " ")), dtype=np.float64, ndmin=2)
        data = np.asarray(data, dtype=np.float64)
        if data.ndim != 2 or min(data.shape) < 2:
            raise ProtocolError(self.name, f"{path.name}: not a 2-D temperature matrix ({data.shape})")
        return data - KELVIN if self.options.units == "k" else data

    def _decode(self, path: Path) -> tuple[np.ndarray, dict[str, Any]]:
        try:
            return self._read_matrix(path).astype(np.float32), {}
        except ProtocolError:
            raise
        except (ValueError, OSError) as exc:
            raise ProtocolError(self.name, f"{path.name}: unreadable temperature file: {exc}") from exc

    def _capture(self, trigger: Trigger, deadline: Deadline) -> FrameSet:
        stale = [p.name for p in self._listing() if p.name not in self._seen]
        if stale:  # written before this trigger: pairing them with it would mislabel the capture
            self.stats.stale_discarded += len(stale)
            self._seen.update(stale)
            log.warning(
                "discarded capture files that predate the trigger",
                device=self.name,
                files=stale[:5],
                count=len(stale),
                trigger_id=trigger.trigger_id,
            )
        self._fire(trigger, deadline)
        path = self._wait_for_new_file(deadline)
        self._seen.add(path.name)
        try:
            temperature, frame_extra = self._decode(path)
        except ProtocolError:
            self.stats.bad_frames += 1
            raise
        want = (self.options.height, self.options.width)
        if self.options.width and self.options.height and temperature.shape != want:
            self.stats.bad_frames += 1
            raise ProtocolError(
                self.name,
                f"{path.name}: {temperature.shape[1]}x{temperature.shape[0]}, expected {want[1]}x{want[0]}",
            )
        try:
            check_plausible(self.name, temperature)
        except ProtocolError:
            self.stats.bad_frames += 1
            raise
        if self._readback.width != temperature.shape[1] or self._readback.height != temperature.shape[0]:
            self._readback.width, self._readback.height = temperature.shape[1], temperature.shape[0]
        self._sequence += 1
        capture_ns = path.stat().st_mtime_ns
        return thermal_frameset(
            self,
            trigger,
            temperature,
            capture_ns,
            self._sequence,
            preview=self.options.preview,
            span_c=self.options.preview_span_c,
            extra={"source_file": path.name, "trigger_requested_ns": trigger.requested_ns},
            frame_extra=frame_extra,
        )


# ----------------------------------------------------------------------------------------- FLIR JPEG


class FlirJpegThermalCameraOptions(FolderThermalCameraOptions):
    pattern: str = "*.jpg"
    # per-session object parameters; None = the value stored in each file
    emissivity: float | None = Field(default=None, gt=0, le=1)
    object_distance_m: float | None = Field(default=None, ge=0, le=10_000)
    reflected_temp_c: float | None = Field(default=None, ge=-100, le=1000)
    atmospheric_temp_c: float | None = Field(default=None, ge=-100, le=200)
    relative_humidity: float | None = Field(default=None, ge=0, le=100, description="0..1 or percent")
    ir_window_temp_c: float | None = Field(default=None, ge=-100, le=1000)
    ir_window_transmission: float | None = Field(default=None, gt=0, le=1)
    keep_jpeg: bool = Field(
        default=False, description="also publish the visible JPEG picture (stream 'visible')"
    )


_OVERRIDES = (
    "emissivity",
    "object_distance_m",
    "reflected_temp_c",
    "atmospheric_temp_c",
    "relative_humidity",
    "ir_window_temp_c",
    "ir_window_transmission",
)


class FlirJpegThermalCamera(FolderThermalCamera):
    """A FLIR camera or app that saves radiometric JPEGs into a folder."""

    kind = "thermal.flir_jpeg"
    Options = FlirJpegThermalCameraOptions

    def __init__(self, name: str, options: FlirJpegThermalCameraOptions, ctx: Any = None):
        super().__init__(name, options, ctx)
        self.overrides = {k: getattr(options, k) for k in _OVERRIDES if getattr(options, k) is not None}

    def set_object_parameters(self, **overrides: float | None) -> dict[str, float]:
        """Change the session's object parameters from the next capture on (``None`` = file value)."""
        unknown = set(overrides) - set(_OVERRIDES)
        if unknown:
            raise DeviceRejected(self.name, f"unknown object parameter(s) {sorted(unknown)}")
        FlirParams().overridden(**{k: v for k, v in overrides.items() if v is not None})  # validates names
        for key, value in overrides.items():
            if value is None:
                self.overrides.pop(key, None)
            else:
                self.overrides[key] = float(value)
        self.settings_generation += 1
        return dict(self.overrides)

    def _decode(self, path: Path) -> tuple[np.ndarray, dict[str, Any]]:
        image = read_flir_jpeg(path, device=self.name)
        try:
            params = image.params.overridden(**self.overrides)
            temperature = image.temperature(**self.overrides)
        except ValueError as exc:
            raise ProtocolError(self.name, f"{path.name}: {exc}") from exc
        return temperature, {
            "flir_params": params.to_dict(),
            "flir_overrides": dict(self.overrides),
            "flir_camera": image.info.get("camera_model"),
            "raw_format": image.raw_format,
        }
