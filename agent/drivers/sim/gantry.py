"""Simulated XYZ gantry (``sim.gantry``): moves take real time (speed, scaled for tests) and arrive exactly.

For a simulated rig that exercises the real serial driver instead, use ``driver = "grbl.gantry"`` with
``port = "grblsim://<name>?time_scale=..."`` (see ``config/gantry_grbl.toml``).
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from agent.drivers.base import Deadline, Role, SimMotionLifecycle
from agent.errors import DeviceError, DeviceTimeout, LimitError, MotionFault

Vec3 = tuple[float, float, float]


class SimGantryOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    travel_mm: Vec3 = (500.0, 500.0, 200.0)
    speed_mm_s: float = Field(default=100.0, gt=0, le=5000)
    settle_s: float = Field(default=0.1, ge=0, le=60)
    time_scale: float = Field(default=1.0, gt=0, le=1.0)
    homed_at_start: bool = Field(default=True, description="False: moves are refused until home()")
    fail_after_moves: int | None = Field(
        default=None, ge=0, description="fault injection: stall after N moves"
    )


class SimGantry(SimMotionLifecycle):
    role = Role.STAGE
    Options = SimGantryOptions

    def __init__(self, name: str, options: SimGantryOptions, ctx: Any = None):
        self.name = name
        self.options = options
        self._pos: list[float] = [0.0, 0.0, 0.0]
        self.homed = options.homed_at_start
        self.moves = 0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._open = False
        self._confirmed = True

    def position(self) -> Vec3:
        return tuple(self._pos)  # type: ignore[return-value]

    def pose(self) -> dict[str, Any]:
        x, y, z = self._pos
        return {"x_mm": round(x, 6), "y_mm": round(y, 6), "z_mm": round(z, 6), "confirmed": self._confirmed}

    def probe(self) -> dict[str, Any]:
        return {
            "device": self.name,
            "kind": "sim.gantry",
            "port": None,
            "firmware": None,
            "state": "open" if self._open else "closed",
            "position_mm": list(self._pos),
            "homed": self.homed,
        }

    def health(self) -> dict[str, Any]:
        return {"ok": self._open, "moves": self.moves, "homed": self.homed}

    def home(self, timeout: float | None = None) -> None:
        self.homed = True
        self._travel((0.0, 0.0, 0.0), timeout)

    def move_to(
        self,
        x: float | None = None,
        y: float | None = None,
        z: float | None = None,
        feed_mm_min: float | None = None,
        timeout: float | None = None,
    ) -> Vec3:
        if not self.homed:
            raise MotionFault(self.name, "gantry is not homed; home it first")
        target = tuple(p if v is None else float(v) for v, p in zip((x, y, z), self._pos, strict=False))
        for axis, value, limit in zip("xyz", target, self.options.travel_mm, strict=False):
            if not 0.0 <= value <= limit:
                raise LimitError(self.name, f"{axis}={value:.3f} mm is outside 0..{limit:g} mm")
        speed = (
            self.options.speed_mm_s if feed_mm_min is None else min(self.options.speed_mm_s, feed_mm_min / 60)
        )
        return self._travel(target, timeout, speed)

    def _travel(self, target: tuple[float, ...], timeout: float | None, speed: float | None = None) -> Vec3:
        if not self._open:
            raise DeviceError(self.name, "gantry is not open")
        if self.options.fail_after_moves is not None and self.moves >= self.options.fail_after_moves:
            raise DeviceTimeout(self.name, "gantry stalled (injected fault): no arrival")
        speed = speed or self.options.speed_mm_s
        start = list(self._pos)
        dist = math.dist(start, target)
        duration = (dist / speed + self.options.settle_s) * self.options.time_scale
        deadline = Deadline(timeout if timeout is not None else duration * 2 + 5.0)
        if duration > deadline.seconds:
            raise DeviceTimeout(
                self.name,
                f"a {dist:.1f} mm move takes {duration:.1f} s, over the {deadline.seconds:.1f} s timeout",
            )
        with self._lock:
            self._stop.clear()
            self._confirmed = False
            t0 = time.monotonic()
            while True:
                frac = min(1.0, (time.monotonic() - t0) / duration) if duration > 0 else 1.0
                self._pos = [a + (b - a) * frac for a, b in zip(start, target, strict=False)]
                if frac >= 1.0:
                    break
                if self._stop.wait(min(0.02, duration)):
                    raise MotionFault(self.name, f"move stopped at {self.position()} mm")
            self._pos = list(target)
            self._confirmed = True
            self.moves += 1
        return self.position()
