"""The small protocols between drivers and the capture engine.

A driver implements one of these (plus ``Device``); the engine and the command layer only ever talk to
these methods, so a new driver plugs in through the registry without touching either. Every method that
can block takes a ``timeout`` in seconds and raises ``DeviceTimeout`` when it runs out.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Protocol, TypeAlias, runtime_checkable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from agent.errors import DeviceError


class Role(StrEnum):
    """What a device is to the engine. A ``StrEnum``: it equals its string (configs, status JSON)."""

    CAMERA = "camera"
    TURNTABLE = "turntable"
    STAGE = "stage"
    STROBE = "strobe"
    SENSOR = "sensor"


MOTION_ROLES = frozenset({Role.TURNTABLE, Role.STAGE})


@runtime_checkable
class Device(Protocol):
    """What every device has. ``safe()`` must never raise: it is called on faults and shutdown."""

    name: str
    role: Role

    def open(self) -> None: ...

    def close(self) -> None: ...

    def safe(self) -> None: ...

    def probe(self) -> dict[str, Any]: ...

    def health(self) -> dict[str, Any]: ...


@dataclass
class CameraSettings:
    """Settings of a camera. ``None`` means "not supported / leave as is"."""

    width: int | None = None
    height: int | None = None
    fps: float | None = None
    exposure_us: float | None = None
    gain: float | None = None  # analogue gain (ISO / 100 for cameras that speak ISO)
    white_balance_k: float | None = None
    auto_exposure: bool | None = None
    auto_white_balance: bool | None = None
    trigger_mode: str | None = None  # "free_run" | "software" | "external"

    def to_dict(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if v is not None}

    def merged(self, other: CameraSettings) -> CameraSettings:
        out = CameraSettings(**self.__dict__)
        for key, value in other.__dict__.items():
            if value is not None:
                setattr(out, key, value)
        return out


@dataclass
class Frame:
    """One image of one stream. ``capture_ns`` is on the host (board) clock."""

    stream: str
    image: np.ndarray
    capture_ns: int
    sequence: int
    device_ts_ns: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class FrameSet:
    """Every stream of one trigger of one camera, with the settings actually in effect."""

    camera: str
    trigger_id: str
    frames: dict[str, Frame]
    settings: dict[str, Any]
    intrinsics: dict[str, Any] | None = None
    ground_truth: dict[str, Any] | None = None
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Trigger:
    """A request to capture: the id ties together every frame set fired by it."""

    trigger_id: str
    requested_ns: int


@runtime_checkable
class Camera(Device, Protocol):
    streams: tuple[str, ...]

    def configure(self, settings: CameraSettings) -> CameraSettings:
        """Apply settings; they take effect from the next grab. Returns the read-back settings."""
        ...

    def settings(self) -> CameraSettings: ...

    def grab(self, trigger: Trigger, timeout: float) -> FrameSet: ...


@runtime_checkable
class Turntable(Device, Protocol):
    def rotate_to(self, angle_deg: float, timeout: float | None = None) -> float:
        """Rotate to an absolute angle and wait until settled; returns the angle reached."""
        ...

    def angle(self) -> float: ...

    def home(self, timeout: float | None = None) -> None: ...

    def stop(self) -> None: ...

    def pose(self) -> dict[str, Any]: ...


@runtime_checkable
class Stage(Device, Protocol):
    """A gantry or any XYZ positioner (millimetres at this interface, like G-code)."""

    def home(self, timeout: float | None = None) -> None: ...

    def move_to(
        self,
        x: float | None = None,
        y: float | None = None,
        z: float | None = None,
        feed_mm_min: float | None = None,
        timeout: float | None = None,
    ) -> tuple[float, float, float]:
        """Move and confirm arrival; returns the confirmed position (mm)."""
        ...

    def position(self) -> tuple[float, float, float]: ...

    def stop(self) -> None: ...

    def pose(self) -> dict[str, Any]: ...


@runtime_checkable
class Strobe(Device, Protocol):
    def fire(
        self, trigger: Trigger, pulse_us: float, delay_us: float = 0.0, timeout: float | None = None
    ) -> dict[str, Any]:
        """Fire the strobe (and trigger lines) once; returns pulse timestamps."""
        ...

    def off(self) -> None: ...


@runtime_checkable
class Sensor(Device, Protocol):
    def read(self, timeout: float | None = None) -> dict[str, float]: ...


# The contract the conformance test checks on every registry entry (tests/drivers/test_conformance.py).
ROLE_PROTOCOLS: dict[Role, type] = {
    Role.CAMERA: Camera,
    Role.TURNTABLE: Turntable,
    Role.STAGE: Stage,
    Role.STROBE: Strobe,
    Role.SENSOR: Sensor,
}
AnyDevice: TypeAlias = Camera | Turntable | Stage | Strobe | Sensor
Devices: TypeAlias = dict[str, AnyDevice]  # name -> device, in config order


def role_of(device: Any) -> Role | None:
    """A device's role, or None for an object that declares none (or an unknown one)."""
    try:
        return Role(getattr(device, "role", None))
    except ValueError:
        return None


def of_role(devices: Devices, *roles: Role) -> dict[str, Any]:
    """The devices of these roles, in config order."""
    return {name: dev for name, dev in devices.items() if role_of(dev) in roles}


# -- commands a driver offers (Klipper's register_command, as a small protocol) ---------------------
class CommandArgs(BaseModel):
    """Base of a device command's arguments: unknown keys, NaN/inf and loose types are refused."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


class NoCommandArgs(CommandArgs):
    pass


class JogArgs(CommandArgs):
    """An incremental jog of a stage, in mm (checked against the soft limits by the driver)."""

    dx: float = Field(default=0.0, ge=-5000, le=5000, description="X increment, mm")
    dy: float = Field(default=0.0, ge=-5000, le=5000, description="Y increment, mm")
    dz: float = Field(default=0.0, ge=-5000, le=5000, description="Z increment, mm")
    feed_mm_min: float | None = Field(default=None, gt=0, le=60000, description="jog feed, mm/min")

    @model_validator(mode="after")
    def _some_motion(self) -> JogArgs:
        if not (self.dx or self.dy or self.dz):
            raise ValueError("give dx, dy and/or dz (mm), not all zero")
        return self


@dataclass(frozen=True)
class CommandSpec:
    """One command a device offers: ``run(args)`` is called with a validated ``args`` model.

    ``moves``: the command moves (or may move) the device, so it is refused while a run uses it.
    ``clears_alarm``: the command is a way out of an alarm (the event log records who used it)."""

    name: str
    summary: str
    run: Callable[[Any], Any]
    args: type[CommandArgs] = NoCommandArgs
    moves: bool = True
    clears_alarm: bool = False


def stage_motion_commands(
    dev: Any, jog: str, jog_cancel: str, feed_hold: str, resume: str
) -> list[CommandSpec]:
    """The jog and hold commands every stage driver offers; the summaries name its own protocol."""
    return [
        CommandSpec("jog", jog, lambda a: dev.jog(a.dx, a.dy, a.dz, a.feed_mm_min), args=JogArgs),
        CommandSpec("jog_cancel", jog_cancel, lambda a: dev.jog_cancel()),
        CommandSpec("feed_hold", feed_hold, lambda a: dev.feed_hold()),
        CommandSpec("resume", resume, lambda a: dev.resume()),
    ]


@runtime_checkable
class Commandable(Protocol):
    """A device that registers its own commands (served over Zenoh and HTTP by ``agent.device_commands``)."""

    def commands(self) -> list[CommandSpec]: ...


class SafeStateMixin:
    """Makes ``safe()`` never raise and remembers the last failure for status reports."""

    name: str
    last_error: str | None = None

    def safe(self) -> None:
        try:
            self._safe()
        except Exception as exc:  # safe() is called while something else already went wrong
            self.last_error = f"safe state failed: {exc}"

    def _safe(self) -> None:
        pass


class SimMotionLifecycle(SafeStateMixin):
    """open/close/stop/safe of a simulated axis: ``_stop`` (an Event) cuts a move short."""

    _stop: threading.Event
    _open: bool

    def open(self) -> None:
        self._open = True

    def close(self) -> None:
        self._open = False

    def _safe(self) -> None:
        self.stop()

    def stop(self) -> None:
        self._stop.set()


class Deadline:
    """A monotonic deadline shared by several blocking steps of one operation."""

    def __init__(self, seconds: float):
        self.seconds = seconds
        self.end = time.monotonic() + seconds

    def remaining(self) -> float:
        return max(0.0, self.end - time.monotonic())

    def expired(self) -> bool:
        return time.monotonic() >= self.end


def interruptible_wait(seconds: float, stop: threading.Event | None = None) -> bool:
    """Sleep that an abort can cut short. Returns True if interrupted."""
    if stop is None:
        time.sleep(max(0.0, seconds))
        return False
    return stop.wait(max(0.0, seconds))


def require_open(device: str, is_open: bool) -> None:
    if not is_open:
        raise DeviceError(device, "device is not open")
