"""Stepper turntable on a PhenoRig MCU board (``mcu.turntable``): closed-loop microsteps, index homing.

The board counts microsteps and reads an encoder; a move is confirmed when the board is ``idle`` with both
the step count and the encoder within ``tolerance_steps`` of the target (a disagreement is a missed step:
``MotionFault``). Steps per revolution and microstepping come from the config and must match the board.
"""

from __future__ import annotations

import math
import time
from typing import Any, Literal

from pydantic import Field

from agent.drivers.base import CommandSpec, Role
from agent.drivers.mcu_protocol import (
    UNKNOWN_ALARM,
    Frame,
    McuDevice,
    McuDeviceOptions,
    event_alarm_code,
    reply_number,
)
from agent.errors import DeviceDisconnected, DeviceError, DeviceRejected, DeviceTimeout, MotionFault


class McuTurntableOptions(McuDeviceOptions):
    steps_per_rev: int = Field(default=200, gt=0, description="full steps of the motor per table turn")
    microstepping: int = Field(default=16, ge=1, le=256)
    gear_ratio: float = Field(default=1.0, gt=0, description="motor turns per table turn")
    has_index: bool = Field(default=True, description="an index sensor marks 0 deg")
    rate_steps_s: float = Field(default=3200.0, gt=0, le=1_000_000, description="microsteps per second")
    accel_steps_s2: float = Field(default=6400.0, gt=0, le=10_000_000)
    direction: Literal["forward", "shortest"] = "forward"
    tolerance_steps: int = Field(default=2, ge=0, le=10_000)
    timeout_factor: float = Field(default=1.5, ge=1.0)
    timeout_margin_s: float = Field(default=2.0, ge=0, le=600)
    time_scale: float = Field(default=1.0, gt=0, le=1.0)


class McuTurntable(McuDevice):
    role = Role.TURNTABLE
    Options = McuTurntableOptions
    board_kind = "turntable"
    kind = "mcu.turntable"

    def __init__(self, name: str, options: McuTurntableOptions, ctx: Any = None):
        super().__init__(name, options, ctx)
        self.steps = 0
        self.encoder = 0
        self.indexed = False
        self.alarm: int | None = None
        self.state: str | None = None
        self.moves = 0
        self._done: set[int] = set()

    @property
    def steps_per_turn(self) -> float:
        return self.options.steps_per_rev * self.options.microstepping * self.options.gear_ratio

    def after_open(self) -> None:
        cfg = self.request("CONFIG")
        problems = []
        if int(cfg["steps_rev"]) != self.options.steps_per_rev:
            problems.append(f"steps_rev {cfg['steps_rev']} != {self.options.steps_per_rev}")
        if int(cfg["microstep"]) != self.options.microstepping:
            problems.append(f"microstep {cfg['microstep']} != {self.options.microstepping}")
        if (cfg.get("index") == "1") != self.options.has_index:
            problems.append(f"index sensor {cfg.get('index')} but config has_index={self.options.has_index}")
        if problems:
            raise DeviceRejected(
                self.name, "board config does not match the rig config: " + "; ".join(problems)
            )
        self._status()

    def on_event(self, frame: Frame) -> None:
        if frame.word in ("DONE", "HOMED") and frame.args.get("id", "").isdigit():
            self._done.add(int(frame.args["id"]))
        elif frame.word == "ALARM":
            self.alarm = event_alarm_code(frame)
            self.indexed = False
        elif frame.word == "HELLO":
            self.indexed = False
        self._wake()

    def _status(self) -> dict[str, str]:
        st = self.request("STATUS")
        self.state = st["state"]
        self.steps = reply_number(self.name, st, "pos", int)
        self.encoder = reply_number(self.name, st, "enc", int)
        self.indexed = st.get("indexed") == "1"
        return st

    def angle(self) -> float:
        return (self.steps / self.steps_per_turn * 360.0) % 360.0

    def pose(self) -> dict[str, Any]:
        step_deg = 360.0 / self.steps_per_turn
        slip = abs(self.encoder - self.steps)
        return {
            "turntable_deg": round(self.angle(), 6),
            "turntable_uncertainty_deg": round(max(0.5, slip) * step_deg, 6),
        }

    def _estimate_s(self, steps: float) -> float:
        v, a = self.options.rate_steps_s, self.options.accel_steps_s2
        steps = abs(steps)
        if v * v / a >= steps:
            return 2 * math.sqrt(steps / a)
        return steps / v + v / a

    def rotate_to(self, angle_deg: float, timeout: float | None = None) -> float:
        with self._op_lock:
            self.ready()
            if self.alarm:
                raise MotionFault(
                    self.name, f"turntable ALARM {self.alarm}; clear it and home first", code=self.alarm
                )
            self._status()
            delta_deg = (angle_deg - self.angle()) % 360.0
            if self.options.direction == "shortest" and delta_deg > 180.0:
                delta_deg -= 360.0
            target = self.steps + round(delta_deg / 360.0 * self.steps_per_turn)
            budget = (
                self._estimate_s(target - self.steps) * self.options.time_scale * self.options.timeout_factor
                + self.options.timeout_margin_s
            )
            if timeout is not None:
                budget = min(budget, timeout)
            self._motion("MOVE", {"pos": target, "rate": self.options.rate_steps_s}, budget, target)
            self.moves += 1
            return self.angle()

    def home(self, timeout: float | None = None) -> None:
        with self._op_lock:
            self.ready()
            if not self.options.has_index:
                self.rotate_to(0.0, timeout)  # no index: 0 deg is where the table was at power-up
                return
            budget = timeout or (
                self._estimate_s(self.steps_per_turn) * self.options.time_scale * self.options.timeout_factor
                + self.options.timeout_margin_s
            )
            self._motion("HOME", {}, budget, 0)
            self.indexed = True

    def _motion(self, verb: str, args: dict[str, Any], budget: float, target: int) -> None:
        rid, _ = self.client.request_with_id(verb, None, **args)  # refused: nothing moves, nothing to stop
        try:
            end = time.monotonic() + budget
            while rid not in self._done:
                if self.alarm:
                    raise MotionFault(
                        self.name, f"turntable ALARM {self.alarm} during {verb}", code=self.alarm
                    )
                st = self._status()
                if st["state"] == "alarm":
                    self.alarm = self.alarm or reply_number(self.name, st, "alarm", int, 0) or UNKNOWN_ALARM
                    continue
                if st["state"] == "idle":
                    break
                if time.monotonic() > end:
                    raise DeviceTimeout(
                        self.name,
                        f"{verb} did not finish within {budget:.2f} s (at step {self.steps} of {target})",
                    )
                with self._cond:
                    self._cond.wait_for(lambda: rid in self._done or self.alarm, self.options.status_poll_s)
            self._done.discard(rid)
            st = self._status()
            tol = self.options.tolerance_steps
            if st["state"] != "idle" or abs(self.steps - target) > tol:
                raise MotionFault(
                    self.name, f"{verb} ended {st['state']} at step {self.steps}, target {target}"
                )
            if abs(self.encoder - target) > tol:
                raise MotionFault(
                    self.name,
                    f"encoder reads {self.encoder}, steps {self.steps}: "
                    f"{abs(self.encoder - target)} microsteps missed",
                )
        except DeviceError as exc:
            if not isinstance(exc, (DeviceDisconnected,)):
                self._stop_quietly()
            self.last_error = str(exc)
            raise

    def clear_alarm(self) -> None:
        with self._op_lock:
            self.ready()
            self.request("CLEAR")
            self.alarm = None

    def recover(self) -> None:
        """After an alarm: CLEAR, then home (a stall or encoder alarm loses the index)."""
        with self._op_lock:
            self.clear_alarm()
            self.home()

    def commands(self) -> list[CommandSpec]:
        return [
            CommandSpec("recover", "CLEAR the alarm, then home", lambda a: self.recover(), clears_alarm=True),
            CommandSpec(
                "unlock", "CLEAR the alarm without homing", lambda a: self.clear_alarm(), clears_alarm=True
            ),
            CommandSpec(
                "home",
                "Home (after an alarm: CLEAR first)",
                lambda a: self.recover() if self.alarm else self.home(),
                clears_alarm=True,
            ),
        ]

    def _stop_quietly(self) -> None:
        try:
            self.client.request("STOP", timeout=min(0.5, self.options.reply_timeout_s))
        except DeviceError:
            pass

    def stop(self) -> None:
        self._stop_quietly()

    def _safe(self) -> None:
        if self.link.is_open:
            self._stop_quietly()

    def probe_state(self) -> dict[str, Any]:
        self._status()
        return {
            "state": self.state,
            "angle_deg": round(self.angle(), 4),
            "steps": self.steps,
            "encoder": self.encoder,
            "indexed": self.indexed,
        }

    def health(self) -> dict[str, Any]:
        return {
            **super().health(),
            "state": self.state,
            "alarm": self.alarm,
            "clear_with": ["unlock", "home", "recover"] if self.alarm else [],
            "moves": self.moves,
        }
