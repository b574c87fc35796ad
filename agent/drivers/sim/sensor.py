"""Simulated environment sensor (``sim.sensor``): air temperature, humidity and illumination.

The values follow a slow deterministic daily cycle around the configured means, so a run's frame
metadata shows plausible, reproducible readings (the water-stress index needs air temperature).
"""

from __future__ import annotations

import math
import time
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from agent.drivers.base import Role, SafeStateMixin
from agent.errors import DeviceError, DeviceTimeout


class SimSensorOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    air_temperature_c: float = Field(default=22.0, ge=-40, le=60)
    humidity_pct: float = Field(default=55.0, ge=0, le=100)
    illuminance_lux: float = Field(default=800.0, ge=0, le=200_000)
    daily_swing_c: float = Field(default=2.0, ge=0, le=20, description="peak-to-mean of the daily cycle")
    fail_every: int | None = Field(
        default=None, ge=1, description="fault injection: every Nth read times out"
    )


class SimEnvironmentSensor(SafeStateMixin):
    role = Role.SENSOR
    Options = SimSensorOptions

    def __init__(self, name: str, options: SimSensorOptions, ctx: Any = None):
        self.name = name
        self.options = options
        self.reads = 0
        self._open = False

    def open(self) -> None:
        self._open = True

    def close(self) -> None:
        self._open = False

    def probe(self) -> dict[str, Any]:
        return {"device": self.name, "kind": "sim.sensor", "state": "open" if self._open else "closed"}

    def health(self) -> dict[str, Any]:
        return {"ok": self._open, "reads": self.reads}

    def read(self, timeout: float | None = None) -> dict[str, float]:
        if not self._open:
            raise DeviceError(self.name, "sensor is not open")
        self.reads += 1
        if self.options.fail_every and self.reads % self.options.fail_every == 0:
            raise DeviceTimeout(self.name, "no reading (injected fault)")
        phase = 2 * math.pi * ((time.time() % 86400) / 86400 - 0.375)  # warmest mid-afternoon
        air = self.options.air_temperature_c + self.options.daily_swing_c * math.sin(phase)
        rh = min(100.0, max(0.0, self.options.humidity_pct - 2.5 * (air - self.options.air_temperature_c)))
        return {
            "air_temperature_c": round(air, 2),
            "relative_humidity_pct": round(rh, 1),
            "illuminance_lux": round(self.options.illuminance_lux, 1),
        }
