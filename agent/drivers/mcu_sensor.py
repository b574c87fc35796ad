"""Environment sensor on a PhenoRig MCU board (``mcu.sensor``): air temperature, humidity, illuminance.

A camera-less device: by default it may reconnect between plan steps (``reconnect = "idle"``).
"""

from __future__ import annotations

from typing import Any

from pydantic import Field

from agent.drivers.base import Role
from agent.drivers.mcu_protocol import McuDevice, McuDeviceOptions
from agent.drivers.serial_link import ReconnectPolicy
from agent.errors import ProtocolError


class McuSensorOptions(McuDeviceOptions):
    reconnect: ReconnectPolicy = ReconnectPolicy.IDLE
    max_age_ms: int = Field(default=5000, gt=0, description="older readings are refused as stale")


class McuEnvironmentSensor(McuDevice):
    role = Role.SENSOR
    Options = McuSensorOptions
    board_kind = "sensor"
    kind = "mcu.sensor"

    def __init__(self, name: str, options: McuSensorOptions, ctx: Any = None):
        super().__init__(name, options, ctx)
        self.last: dict[str, float] | None = None

    def read(self, timeout: float | None = None) -> dict[str, float]:
        with self._op_lock:
            self.ready()
            r = self.request("READ", timeout)
            try:
                reading = {
                    "air_temperature_c": float(r["t"]),
                    "relative_humidity_pct": float(r["rh"]),
                    "illuminance_lux": float(r["lux"]),
                }
                age = int(r.get("age_ms", 0))
            except (KeyError, ValueError) as exc:
                raise ProtocolError(self.name, f"READ reply {r} lacks t/rh/lux: {exc}") from None
            if age > self.options.max_age_ms:
                raise ProtocolError(self.name, f"reading is {age} ms old (sensor stuck?)")
            if not (
                -40 <= reading["air_temperature_c"] <= 85 and 0 <= reading["relative_humidity_pct"] <= 100
            ):
                raise ProtocolError(self.name, f"reading {reading} outside the sensor's range")
            self.last = reading
            return reading

    def probe_state(self) -> dict[str, Any]:
        return {"state": self.request("STATUS").get("state"), "reading": self.read()}
