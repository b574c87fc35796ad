"""Environment sensor on a PhenoRig MCU board (``mcu.sensor``): air temperature, humidity, illuminance.

A camera-less device: by default it may reconnect between plan steps (``reconnect = "idle"``).
"""

from __future__ import annotations

from typing import Any

from pydantic import Field

from agent.drivers.base import Role
from agent.drivers.mcu_protocol import McuDevice, McuDeviceOptions, reply_number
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
            reading = {
                "air_temperature_c": reply_number(self.name, r, "t"),
                "relative_humidity_pct": reply_number(self.name, r, "rh"),
                "illuminance_lux": reply_number(self.name, r, "lux"),
            }
            age = reply_number(self.name, r, "age_ms", int, 0)
            if age > self.options.max_age_ms:
                raise ProtocolError(self.name, f"reading is {age} ms old (sensor stuck?)")
            if not (
                -40 <= reading["air_temperature_c"] <= 85
                and 0 <= reading["relative_humidity_pct"] <= 100
                and reading["illuminance_lux"] >= 0
            ):
                raise ProtocolError(self.name, f"reading {reading} outside the sensor's range")
            self.last = reading
            return reading

    def probe_state(self) -> dict[str, Any]:
        return {"state": self.request("STATUS").get("state"), "reading": self.read()}
