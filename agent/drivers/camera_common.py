"""What every real camera driver shares: connection state, reconnect by hardware id, fault counters.

A driver subclasses ``CameraBase`` and implements four hooks:

- ``_connect()``: open the device; the first time by the configured source, afterwards by
  ``self.hardware_id`` only (never "whatever is at index 0"); sets ``self.hardware_id``.
- ``_disconnect()``: release the device; must not raise.
- ``_apply(settings) -> CameraSettings``: send settings, return what the device reports back.
- ``_capture(trigger, deadline) -> FrameSet``: one frame set for the trigger, raising ``DeviceTimeout``,
  ``DeviceDisconnected`` or ``ProtocolError``.

Rules the base enforces, so every driver behaves the same:

- A vanished camera is reported at once (the grab raises ``DeviceDisconnected``, ``health()`` says
  ``connected: false``); it is reopened by its hardware id at the start of the next grab (between plan
  steps) or by an explicit ``reconnect()``.
- Every connection has an epoch number; a frame set is built from frames of a single epoch, and one
  whose capture straddled a reconnect is refused.
- Settings change between grabs: ``configure()`` returns the read-back, and the next frame set carries
  the read-back values and a higher ``settings_generation``.
"""

from __future__ import annotations

import threading
import time
from dataclasses import asdict, dataclass
from typing import Any

import structlog

from agent.drivers.base import CameraSettings, Deadline, FrameSet, Role, SafeStateMixin, Trigger
from agent.errors import DeviceDisconnected, DeviceError, DeviceTimeout, ProtocolError

log = structlog.get_logger("phenorig.camera")

TRIGGER_MODES = ("free_run", "software", "external")


def monotonic_to_wall_ns(
    monotonic_ns: int, *, now_wall_ns: int | None = None, now_mono_ns: int | None = None
) -> int:
    """Map a CLOCK_MONOTONIC timestamp (V4L2 buffers, depthai host-synced clock) to the host wall clock."""
    now_wall_ns = time.time_ns() if now_wall_ns is None else now_wall_ns
    now_mono_ns = time.monotonic_ns() if now_mono_ns is None else now_mono_ns
    return now_wall_ns - (now_mono_ns - int(monotonic_ns))


@dataclass
class CameraStats:
    grabs: int = 0
    framesets: int = 0
    dropped: int = 0  # frames the rig wanted and did not get (timeouts, bad frames)
    late: int = 0  # frame sets taken more than 2.5 frame periods after their trigger
    timeouts: int = 0
    bad_frames: int = 0
    stale_discarded: int = 0  # buffered frames older than the trigger / settings change
    disconnects: int = 0
    reconnects: int = 0
    rejected_settings: int = 0


def settings_differ(requested: CameraSettings, actual: CameraSettings, rel_tol: float) -> dict[str, Any]:
    """Fields where the device reports something other than what was asked: {field: (asked, got)}."""
    out: dict[str, Any] = {}
    for key, want in requested.to_dict().items():
        got = getattr(actual, key)
        if got is None:
            out[key] = (want, None)
        elif isinstance(want, bool) or isinstance(want, str):
            if want != got:
                out[key] = (want, got)
        elif abs(float(got) - float(want)) > rel_tol * max(abs(float(want)), 1e-9):
            out[key] = (want, got)
    return out


class CameraBase(SafeStateMixin):
    role = Role.CAMERA
    kind = "camera"
    streams: tuple[str, ...] = ()

    def __init__(self, name: str, options: Any, ctx: Any = None):
        self.name = name
        self.options = options
        self.ctx = ctx
        self.hardware_id: str | None = getattr(options, "hardware_id", None)
        self.stats = CameraStats()
        self.epoch = 0
        self.settings_generation = 0
        self.settings_applied_ns = 0  # host wall clock when the last configure() returned
        self.last_error: str | None = None
        self._readback = CameraSettings()
        self._open = False
        self._connected = False
        self._lock = threading.RLock()

    # hooks --------------------------------------------------------------------------------------
    def _connect(self) -> None:
        raise NotImplementedError

    def _disconnect(self) -> None:
        raise NotImplementedError

    def _apply(self, settings: CameraSettings) -> CameraSettings:
        raise NotImplementedError

    def _capture(self, trigger: Trigger, deadline: Deadline) -> FrameSet:
        raise NotImplementedError

    def _initial_settings(self) -> CameraSettings:
        """Settings from the config, applied on every (re)connect."""
        return CameraSettings()

    # lifecycle ----------------------------------------------------------------------------------
    def open(self) -> None:
        with self._lock:
            self._connect()
            self._connected = True
            self._open = True
            self.epoch += 1
            self._apply_initial()
            log.info("camera opened", device=self.name, hardware_id=self.hardware_id, epoch=self.epoch)

    def _apply_initial(self) -> None:
        initial = self._initial_settings()
        self._readback = self._apply(initial) if initial.to_dict() else self._read_settings()
        self.settings_generation += 1
        self.settings_applied_ns = time.time_ns()

    def _read_settings(self) -> CameraSettings:
        return self._apply(CameraSettings())

    def close(self) -> None:
        with self._lock:
            self._open = False
            self._connected = False
            self._disconnect()

    def _safe(self) -> None:
        pass  # a camera holds no energy; nothing to switch off

    def reconnect(self) -> None:
        """Drop the connection and open the same physical camera again by its hardware id."""
        with self._lock:
            if not self._open:
                raise DeviceError(self.name, "camera is not open")
            self._disconnect()
            self._connected = False
            try:
                self._connect()
            except DeviceError as exc:
                self.last_error = str(exc)
                raise DeviceDisconnected(
                    self.name, f"camera {self.hardware_id} is still gone: {exc.detail}"
                ) from exc
            self._connected = True
            self.epoch += 1
            self.stats.reconnects += 1
            self._apply_initial()
            log.warning(
                "camera reopened by hardware id",
                device=self.name,
                hardware_id=self.hardware_id,
                epoch=self.epoch,
            )

    def lost(self, reason: str) -> DeviceDisconnected:
        """Mark the camera as vanished; returns the error for the caller to raise."""
        self._connected = False
        self.stats.disconnects += 1
        self.last_error = reason
        log.error("camera vanished", device=self.name, hardware_id=self.hardware_id, reason=reason)
        return DeviceDisconnected(self.name, reason)

    def probe(self) -> dict[str, Any]:
        return {
            "device": self.name,
            "kind": self.kind,
            "hardware_id": self.hardware_id,
            "state": ("open" if self._connected else "disconnected") if self._open else "closed",
            "streams": list(self.streams),
            "settings": self._readback.to_dict(),
        }

    def late_after_ns(self) -> int | None:
        """How long after the trigger a frame may be taken and still count as on time (2.5 frame periods)."""
        fps = self._readback.fps
        return int(2.5e9 / fps) if fps else None

    def _note_lateness(self, trigger: Trigger, frameset: FrameSet) -> None:
        limit = self.late_after_ns()
        if limit is None or not frameset.frames or trigger.requested_ns <= 0:
            return
        delay = min(f.capture_ns for f in frameset.frames.values()) - trigger.requested_ns
        if delay > limit:
            self.stats.late += 1
            frameset.extra["late_ms"] = round(delay / 1e6, 3)

    def health(self) -> dict[str, Any]:
        return {
            "ok": self._open and self._connected,
            "connected": self._connected,
            "epoch": self.epoch,
            "last_error": self.last_error,
            **asdict(self.stats),
        }

    # settings -----------------------------------------------------------------------------------
    def settings(self) -> CameraSettings:
        return CameraSettings(**self._readback.__dict__)

    def configure(self, settings: CameraSettings) -> CameraSettings:
        """Apply now; the next frame set is the first one taken with them (and carries the read-back)."""
        if settings.trigger_mode is not None and settings.trigger_mode not in TRIGGER_MODES:
            raise DeviceError(
                self.name, f"trigger mode {settings.trigger_mode!r} is not one of {TRIGGER_MODES}"
            )
        with self._lock:
            if not self._open or not self._connected:
                raise DeviceError(self.name, "camera is not connected; settings not applied")
            try:
                self._readback = self._apply(settings)
            except DeviceError:
                self.stats.rejected_settings += 1
                raise
            self.settings_generation += 1
            self.settings_applied_ns = time.time_ns()
            return self.settings()

    # capture ------------------------------------------------------------------------------------
    def grab(self, trigger: Trigger, timeout: float) -> FrameSet:
        with self._lock:
            if not self._open:
                raise DeviceError(self.name, "camera is not open")
            deadline = Deadline(timeout)
            if not self._connected:  # vanished during an earlier step: reopen before this one
                self.reconnect()
            epoch = self.epoch
            self.stats.grabs += 1
            try:
                frameset = self._capture(trigger, deadline)
            except DeviceTimeout as exc:
                self.stats.timeouts += 1
                self.stats.dropped += 1
                self.last_error = str(exc)
                raise
            except ProtocolError as exc:
                self.stats.dropped += 1
                self.last_error = str(exc)
                raise
            except DeviceDisconnected as exc:
                if self._connected:
                    self.lost(exc.detail)
                raise
            if self.epoch != epoch or not self._connected:
                raise DeviceDisconnected(self.name, "connection changed during the grab; frame set refused")
            self.stats.framesets += 1
            self._note_lateness(trigger, frameset)
            frameset.extra.setdefault("hardware_id", self.hardware_id)
            frameset.extra["connection_epoch"] = epoch
            frameset.extra["settings_generation"] = self.settings_generation
            return frameset


def next_good(
    name: str,
    deadline: Deadline,
    fetch: Any,
    check: Any,
    stats: Any,
    what: str = "frame set",
) -> Any:
    """The next well-formed item of a device queue before ``deadline``.

    ``fetch(remaining_s)`` returns an item or None (nothing yet) and raises the driver's own lost-device
    error; ``check(item)`` returns why an item is bad, or None. Bad items are dropped and counted in
    ``stats.bad_frames`` (the first one logged); with none good in time, the error says which it was.
    """
    bad, problem = 0, None
    while True:
        remaining = deadline.remaining()
        if remaining <= 0:
            if bad:
                raise ProtocolError(name, f"{bad} bad {what}s and no good one: {problem}")
            raise DeviceTimeout(name, f"no {what} within {deadline.seconds:.2f} s")
        item = fetch(remaining)
        if item is None:
            continue
        problem = check(item)
        if problem is None:
            return item
        bad += 1
        stats.bad_frames += 1
        if bad == 1:
            log.warning(f"bad {what} dropped", device=name, problem=problem)
