"""Strobe (and camera trigger) on header GPIO pins through libgpiod 2 (``gpio.strobe``).

For boards where the LED driver's enable and the camera trigger hang off header pins. The lines are
requested as outputs, inactive, and held for the device's lifetime; ``fire`` waits the delay, drives the
trigger and strobe lines active together, holds for the pulse width (sleep, then a busy-wait for the last
stretch so the width is accurate to tens of microseconds) and releases them. The duty-cycle guard is the
same as the MCU controller's. Any failure drives every line inactive.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from agent.drivers.base import Role, SafeStateMixin, Trigger
from agent.drivers.mcu_strobe import duty_guard
from agent.errors import DeviceError, DeviceUnavailable

BUSY_WAIT_S = 0.002


class GpioStrobeOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    chip: str = Field(default="/dev/gpiochip0")
    strobe_lines: list[int] = Field(min_length=1, description="line offsets of the LED driver enables")
    trigger_lines: list[int] = Field(default_factory=list, description="camera trigger outputs")
    active_low: bool = False
    trigger_pulse_us: float = Field(default=100.0, gt=0, le=100_000)
    max_duty: float = Field(default=0.10, gt=0, le=1.0)
    max_pulse_us: float = Field(default=10_000.0, gt=0, le=1_000_000)
    duty_window_s: float = Field(default=1.0, gt=0, le=60)
    consumer: str = "phenorig-strobe"


def _precise_wait(until_ns: int) -> None:
    remaining = (until_ns - time.monotonic_ns()) / 1e9
    if remaining > BUSY_WAIT_S:
        time.sleep(remaining - BUSY_WAIT_S)
    while time.monotonic_ns() < until_ns:
        pass


class GpioStrobe(SafeStateMixin):
    role = Role.STROBE
    Options = GpioStrobeOptions
    kind = "gpio.strobe"

    def __init__(
        self,
        name: str,
        options: GpioStrobeOptions,
        ctx: Any = None,
        request_lines: Callable[..., Any] | None = None,
    ):
        self.name = name
        self.options = options
        self._request_lines = request_lines
        self._request: Any = None
        self.history: deque[tuple[float, float]] = deque(maxlen=10_000)
        self.pulses = 0
        self.lit = False

    def _gpiod(self) -> tuple[Any, Any, Any]:
        try:
            import gpiod
            from gpiod.line import Direction, Value
        except ImportError as exc:
            raise DeviceUnavailable(
                self.name, f"the gpiod package (libgpiod 2) is not installed: {exc}"
            ) from exc
        return gpiod, Direction, Value

    def open(self) -> None:
        gpiod, direction, value = self._gpiod()
        self._active, self._inactive = value.ACTIVE, value.INACTIVE
        offsets = list(dict.fromkeys(self.options.strobe_lines + self.options.trigger_lines))
        settings = gpiod.LineSettings(
            direction=direction.OUTPUT, output_value=value.INACTIVE, active_low=self.options.active_low
        )
        request = self._request_lines or gpiod.request_lines
        try:
            self._request = request(
                self.options.chip, consumer=self.options.consumer, config={tuple(offsets): settings}
            )
        except (OSError, ValueError) as exc:
            raise DeviceError(
                self.name, f"cannot request lines {offsets} on {self.options.chip}: {exc}"
            ) from exc

    def close(self) -> None:
        self.safe()
        if self._request is not None:
            try:
                self._request.release()
            finally:
                self._request = None

    def off(self) -> None:
        if self._request is None:
            return
        lines = self.options.strobe_lines + self.options.trigger_lines
        self._request.set_values({off: self._inactive for off in lines})
        self.lit = False

    def _safe(self) -> None:
        self.off()

    def fire(
        self, trigger: Trigger, pulse_us: float, delay_us: float = 0.0, timeout: float | None = None
    ) -> dict[str, Any]:
        if self._request is None:
            raise DeviceError(self.name, "strobe is not open")
        duty_guard(
            self.name,
            self.history,
            pulse_us,
            self.options.max_pulse_us,
            self.options.max_duty,
            self.options.duty_window_s,
        )
        strobe_on = {off: self._active for off in self.options.strobe_lines}
        trig_on = {off: self._active for off in self.options.trigger_lines}
        try:
            start_ns = time.monotonic_ns() + int(delay_us * 1000)
            _precise_wait(start_ns)
            self._request.set_values({**strobe_on, **trig_on})
            on_ns = time.monotonic_ns()
            self.lit = True
            trig_off_ns = on_ns + int(self.options.trigger_pulse_us * 1000)
            strobe_off_ns = on_ns + int(pulse_us * 1000)
            off_ns = on_ns
            for when, lines, is_strobe in sorted(
                [
                    (trig_off_ns, self.options.trigger_lines, False),
                    (strobe_off_ns, self.options.strobe_lines, True),
                ]
            ):
                if lines:
                    _precise_wait(when)
                    self._request.set_values({off: self._inactive for off in lines})
                    if is_strobe:
                        off_ns = time.monotonic_ns()
        except Exception:
            self.safe()
            raise
        finally:
            self.lit = False
        self.history.append((time.monotonic(), pulse_us))
        self.pulses += 1
        return {
            "trigger_id": trigger.trigger_id,
            "pulse_start_ns": on_ns,
            "pulse_end_ns": off_ns,
            "pulse_us": (off_ns - on_ns) / 1000.0,
            "delay_us": delay_us,
            "strobe_lines": self.options.strobe_lines,
            "trigger_lines": self.options.trigger_lines,
        }

    def probe(self) -> dict[str, Any]:
        return {
            "device": self.name,
            "kind": self.kind,
            "port": self.options.chip,
            "firmware": None,
            "state": "open" if self._request is not None else "closed",
            "lines": self.options.strobe_lines + self.options.trigger_lines,
        }

    def health(self) -> dict[str, Any]:
        return {"ok": self._request is not None, "pulses": self.pulses, "lit": self.lit}
