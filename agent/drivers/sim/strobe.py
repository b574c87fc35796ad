"""Simulated strobe: records each pulse, with the same duty-cycle guard as real LED drivers."""

from __future__ import annotations

import time
from collections import deque
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from agent.drivers.base import Role, SafeStateMixin, Trigger
from agent.errors import DeviceError, LimitError


class SimStrobeOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    max_duty: float = Field(default=0.10, gt=0, le=1.0, description="LED driver duty-cycle rating")
    max_pulse_us: float = Field(default=10_000.0, gt=0, le=1_000_000)
    duty_window_s: float = Field(default=1.0, gt=0, le=60)


class SimStrobe(SafeStateMixin):
    role = Role.STROBE
    Options = SimStrobeOptions

    def __init__(self, name: str, options: SimStrobeOptions, ctx: Any = None):
        self.name = name
        self.options = options
        self.pulses: deque[tuple[int, float]] = deque(maxlen=10_000)
        self.lit = False
        self._open = False

    def open(self) -> None:
        self._open = True

    def close(self) -> None:
        self.off()
        self._open = False

    def _safe(self) -> None:
        self.off()

    def off(self) -> None:
        self.lit = False

    def probe(self) -> dict[str, Any]:
        return {"device": self.name, "kind": "sim.strobe", "state": "open" if self._open else "closed"}

    def health(self) -> dict[str, Any]:
        return {"ok": self._open, "pulses": len(self.pulses), "lit": self.lit}

    def duty(self, now_ns: int | None = None, extra_us: float = 0.0) -> float:
        now_ns = now_ns or time.monotonic_ns()
        window_ns = self.options.duty_window_s * 1e9
        on_us = sum(w for t, w in self.pulses if now_ns - t < window_ns) + extra_us
        return on_us / (self.options.duty_window_s * 1e6)

    def fire(
        self, trigger: Trigger, pulse_us: float, delay_us: float = 0.0, timeout: float | None = None
    ) -> dict[str, Any]:
        if not self._open:
            raise DeviceError(self.name, "strobe is not open")
        if not 0 < pulse_us <= self.options.max_pulse_us:
            raise LimitError(self.name, f"pulse {pulse_us} us outside (0, {self.options.max_pulse_us}] us")
        if self.duty(extra_us=pulse_us) > self.options.max_duty:
            raise LimitError(
                self.name, f"pulse would exceed the {self.options.max_duty:.0%} duty-cycle rating"
            )
        t = time.monotonic_ns() + int(delay_us * 1000)
        self.pulses.append((t, pulse_us))
        return {
            "trigger_id": trigger.trigger_id,
            "pulse_start_ns": time.time_ns() + int(delay_us * 1000),
            "pulse_us": pulse_us,
        }
