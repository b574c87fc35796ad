"""Simulated turntable: rotation takes real time (speed), then a settle time; scaled for tests."""

from __future__ import annotations

import threading
import time
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from agent.drivers.base import Deadline, Role, SimMotionLifecycle
from agent.errors import DeviceError, DeviceTimeout


class SimTurntableOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    speed_dps: float = Field(default=60.0, gt=0, le=3600, description="rotation speed, degrees/s")
    settle_s: float = Field(default=0.5, ge=0, le=60, description="mechanical settling after a stop")
    time_scale: float = Field(default=1.0, gt=0, le=1.0, description="multiplies every duration (tests)")
    fail_after_moves: int | None = Field(default=None, ge=0, description="fault injection: jam after N moves")


class SimTurntable(SimMotionLifecycle):
    role = Role.TURNTABLE
    Options = SimTurntableOptions

    def __init__(self, name: str, options: SimTurntableOptions, ctx: Any = None):
        self.name = name
        self.options = options
        self._angle = 0.0
        self._moves = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._open = False

    def angle(self) -> float:
        return self._angle

    def pose(self) -> dict[str, Any]:
        return {"turntable_deg": round(self._angle, 6), "turntable_uncertainty_deg": 0.0}

    def probe(self) -> dict[str, Any]:
        return {
            "device": self.name,
            "kind": "sim.turntable",
            "state": "open" if self._open else "closed",
            "angle_deg": self._angle,
        }

    def health(self) -> dict[str, Any]:
        return {"ok": self._open, "angle_deg": round(self._angle, 3), "moves": self._moves}

    def home(self, timeout: float | None = None) -> None:
        self.rotate_to(0.0, timeout)

    def rotate_to(self, angle_deg: float, timeout: float | None = None) -> float:
        if not self._open:
            raise DeviceError(self.name, "turntable is not open")
        target = angle_deg % 360.0
        delta = (target - self._angle) % 360.0  # a cheap table turns one way only
        duration = (delta / self.options.speed_dps + self.options.settle_s) * self.options.time_scale
        deadline = Deadline(timeout if timeout is not None else duration * 2 + 5.0)
        if duration > deadline.seconds:
            raise DeviceTimeout(
                self.name,
                f"a {delta:.1f} deg turn takes {duration:.1f} s, over the {deadline.seconds:.1f} s timeout",
            )
        if self.options.fail_after_moves is not None and self._moves >= self.options.fail_after_moves:
            raise DeviceTimeout(self.name, "turntable jammed (injected fault): no arrival")
        with self._lock:
            self._stop.clear()
            start_angle = self._angle
            t0 = time.monotonic()
            while True:
                elapsed = time.monotonic() - t0
                frac = min(1.0, elapsed / duration) if duration > 0 else 1.0
                self._angle = (start_angle + delta * frac) % 360.0
                if frac >= 1.0:
                    break
                if self._stop.wait(min(0.02, max(0.0, duration - elapsed))):
                    raise DeviceError(self.name, f"rotation stopped at {self._angle:.2f} deg")
            self._angle = target
            self._moves += 1
        return self._angle
