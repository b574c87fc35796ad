"""The emulated GRBL 1.1 board's constants (each citing GRBL's source), G-code errors, and its motion
model: planner blocks and trapezoidal segments (``fake_firmware.grbl`` is the board)."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

VERSION = "1.1h.20190825"
BANNER = "Grbl 1.1h ['$' for help]"
RX_BUFFER = 128
PLANNER_BLOCKS = 15
LINE_MAX = 80
TICK_S = 0.002

DEFAULT_SETTINGS: dict[int, float] = {
    0: 10,
    1: 25,
    2: 0,
    3: 0,
    4: 0,
    5: 0,
    6: 0,
    10: 1,
    11: 0.010,
    12: 0.002,
    13: 0,
    20: 1,
    21: 1,
    22: 1,
    23: 0,
    24: 200.0,
    25: 2000.0,
    26: 250,
    27: 1.0,
    30: 1000,
    31: 0,
    32: 0,
    100: 80.0,
    101: 80.0,
    102: 400.0,
    110: 5000.0,
    111: 5000.0,
    112: 1000.0,
    120: 500.0,
    121: 500.0,
    122: 100.0,
    130: 600.0,
    131: 400.0,
    132: 150.0,
}
INT_SETTINGS = {0, 1, 2, 3, 4, 5, 6, 10, 13, 20, 21, 22, 23, 26, 30, 31, 32}
LOCKING_ALARMS = {1, 2}  # protocol.c: only hard and soft limits wait for a new reset
ALARM_REPORT_DELAY_S = 0.5  # report.c report_alarm_message(): delay_ms(500)
HOMING_SEARCH_SCALAR = 1.5  # config.h HOMING_AXIS_SEARCH_SCALAR: seek travel = 1.5 x max travel
HOMING_LOCATE_SCALAR = 5.0  # config.h HOMING_AXIS_LOCATE_SCALAR
HOMING_CYCLES = ((2,), (0, 1))  # config.h HOMING_CYCLE_0 (Z), HOMING_CYCLE_1 (X and Y)
WCO_REFRESH = (10, 30)  # config.h REPORT_WCO_REFRESH_IDLE_COUNT / _BUSY_COUNT
OVR_REFRESH = (10, 20)  # config.h REPORT_OVR_REFRESH_IDLE_COUNT / _BUSY_COUNT
SWITCH_EPS_MM = 1e-3
WORD = re.compile(r"([A-Z])([-+]?(?:\d+\.?\d*|\.\d+))")


class GcodeError(Exception):
    def __init__(self, code: int):
        self.code = code


@dataclass
class Block:
    target: tuple[float, float, float]
    feed_mm_min: float
    jog: bool = False
    line_no: int | None = None


class Segment:
    """Trapezoidal motion from ``start`` towards ``target``: starts at speed ``v0``, ends at rest."""

    def __init__(
        self,
        start: list[float],
        target: tuple[float, float, float],
        vmax: float,
        accel: float,
        t0: float,
        v0: float = 0.0,
    ):
        self.start = list(start)
        self.target = tuple(target)
        delta = [b - a for a, b in zip(start, target, strict=False)]
        self.length = math.sqrt(sum(d * d for d in delta))
        self.unit = [d / self.length for d in delta] if self.length > 0 else [0.0, 0.0, 0.0]
        self.t0 = t0
        self.accel = accel
        self.v0 = v0
        self.decel = accel
        vpeak = min(vmax, math.sqrt(max(0.0, (2 * accel * self.length + v0 * v0) / 2)))
        if vpeak < v0:  # cannot stop in time at the rated deceleration: brake harder
            vpeak = v0
            self.decel = v0 * v0 / (2 * self.length) if self.length > 0 else accel
        self.vpeak = vpeak
        self.t1 = (vpeak - v0) / accel if accel > 0 else 0.0
        self.d1 = (vpeak * vpeak - v0 * v0) / (2 * accel) if accel > 0 else 0.0
        self.t3 = vpeak / self.decel if self.decel > 0 else 0.0
        self.d3 = vpeak * vpeak / (2 * self.decel) if self.decel > 0 else 0.0
        d2 = max(0.0, self.length - self.d1 - self.d3)
        self.t2 = d2 / vpeak if vpeak > 0 else 0.0
        self.duration = self.t1 + self.t2 + self.t3 if self.length > 0 else 0.0

    def state_at(self, t: float) -> tuple[float, float]:
        """Distance travelled and speed at board time ``t``."""
        dt = t - self.t0
        if dt <= 0:
            return 0.0, self.v0
        if dt < self.t1:
            return self.v0 * dt + 0.5 * self.accel * dt * dt, self.v0 + self.accel * dt
        dt -= self.t1
        if dt < self.t2:
            return self.d1 + self.vpeak * dt, self.vpeak
        dt -= self.t2
        if dt < self.t3:
            return (
                self.d1 + self.vpeak * self.t2 + self.vpeak * dt - 0.5 * self.decel * dt * dt,
                self.vpeak - self.decel * dt,
            )
        return self.length, 0.0

    def position(self, t: float) -> list[float]:
        s, _ = self.state_at(t)
        return [a + u * s for a, u in zip(self.start, self.unit, strict=False)]

    def done(self, t: float) -> bool:
        return t - self.t0 >= self.duration


UNSTORED = re.compile(r"\([^)]*\)?|;.*|[\x00- ]")  # comments, whitespace and control characters


def stored_chars(line: str) -> int:
    """What protocol_main_loop() stores of a line: comments and characters <= ' ' are dropped."""
    return len(UNSTORED.sub("", line))
