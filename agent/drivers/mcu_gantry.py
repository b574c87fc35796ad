"""Gantry on a PhenoRig MCU board (``mcu.gantry``), e.g. the STM32 gantry controller.

``MOVE`` is answered ``OK`` as soon as the board accepts it; arrival is the ``! DONE id=<rid>`` event,
confirmed by a ``STATUS`` that says ``idle`` at the target within tolerance. While moving the driver polls
``STATUS`` (a silent board is a ``DeviceTimeout`` within ``reply_timeout_s``); ``! ALARM`` is a
``MotionFault``. Soft limits from the config are checked before anything is sent; the move deadline is
computed from distance, feed and acceleration (time held by ``feed_hold`` does not count).
"""

from __future__ import annotations

import math
import time
from typing import Any

from pydantic import Field

from agent.drivers.base import CommandSpec, Role, stage_motion_commands
from agent.drivers.mcu_protocol import (
    UNKNOWN_ALARM,
    Frame,
    McuDevice,
    McuDeviceOptions,
    event_alarm_code,
    floats,
    reply_number,
    reply_numbers,
)
from agent.errors import (
    DeviceDisconnected,
    DeviceError,
    DeviceRejected,
    DeviceTimeout,
    LimitError,
    MotionFault,
)

AXES = "xyz"
ALARMS = {1: "limit switch hit", 2: "stall detected (position lost)", 3: "stepper driver fault"}

Vec3 = tuple[float, float, float]


class McuGantryOptions(McuDeviceOptions):
    travel_mm: Vec3 = Field(description="must match the board's CONFIG travel")
    soft_limits_mm: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] | None = None
    feed_mm_min: float = Field(default=3000.0, gt=0, le=100_000)
    accel_mm_s2: float | None = Field(default=None, gt=0, description="default: the board's CONFIG accel")
    position_tolerance_mm: float = Field(default=0.01, gt=0, le=10)
    timeout_factor: float = Field(default=1.5, ge=1.0)
    timeout_margin_s: float = Field(default=2.0, ge=0, le=600)
    home_timeout_s: float = Field(default=60.0, gt=0, le=3600)
    time_scale: float = Field(default=1.0, gt=0, le=1.0)


class McuAlarm(MotionFault):
    pass


class McuGantry(McuDevice):
    role = Role.STAGE
    Options = McuGantryOptions
    board_kind = "gantry"
    kind = "mcu.gantry"

    def __init__(self, name: str, options: McuGantryOptions, ctx: Any = None):
        super().__init__(name, options, ctx)
        self.board_config: dict[str, str] = {}
        self.homed = False
        self.alarm: int | None = None
        self.confirmed: Vec3 | None = None
        self.state: str | None = None
        self.last_pos: Vec3 | None = None
        self.moves = 0
        self._target: Vec3 | None = None
        self._done_ids: set[int] = set()

    def after_open(self) -> None:
        self.board_config = self.request("CONFIG")
        travel = floats(self.board_config["travel"])
        if any(abs(a - b) > 1e-3 for a, b in zip(travel, self.options.travel_mm, strict=False)):
            raise DeviceRejected(
                self.name, f"board travel {travel} mm does not match the config {self.options.travel_mm} mm"
            )
        st = self.status()
        self.homed = st["homed"] == "1"

    # -- events -------------------------------------------------------------------------------
    def on_event(self, frame: Frame) -> None:
        if frame.word in ("DONE", "HOMED") and frame.args.get("id", "").isdigit():
            self._done_ids.add(int(frame.args["id"]))
        elif frame.word == "ALARM":
            self.alarm = event_alarm_code(frame)
            self.homed = False
            self.confirmed = None
        elif frame.word == "HELLO":  # the board rebooted under us: its position is gone
            self.homed = False
            self.confirmed = None
        self._wake()

    def _alarm_error(self) -> McuAlarm:
        code = self.alarm or 0
        return McuAlarm(self.name, f"gantry ALARM {code}: {ALARMS.get(code, 'fault')}", code=code)

    # -- queries ------------------------------------------------------------------------------
    def status(self) -> dict[str, str]:
        st = self.request("STATUS")
        self.state = st.get("state")
        pos = reply_numbers(self.name, st, "pos", 3)
        self.last_pos = pos  # type: ignore[assignment]
        return st

    def position(self) -> Vec3:
        with self._op_lock:
            self.ready()
            self.status()
            return self.last_pos  # type: ignore[return-value]

    def _limits(self) -> list[tuple[float, float]]:
        if self.options.soft_limits_mm is not None:
            return [tuple(r) for r in self.options.soft_limits_mm]
        return [(0.0, t) for t in self.options.travel_mm]

    def estimate_move_s(self, start: Vec3, target: Vec3, feed_mm_min: float) -> float:
        length = math.dist(start, target)
        if length == 0:
            return 0.0
        v = min(feed_mm_min, float(self.board_config.get("vmax", feed_mm_min))) / 60.0
        a = self.options.accel_mm_s2 or float(self.board_config.get("accel", 100.0))
        if v * v / a >= length:
            return 2 * math.sqrt(length / a)
        return length / v + v / a

    # -- motion -------------------------------------------------------------------------------
    def home(self, timeout: float | None = None) -> None:
        with self._op_lock:
            self.ready()
            self._check_alarm()
            self.confirmed = None
            self._run_motion(
                "HOME",
                {},
                timeout or self.options.home_timeout_s * self.options.time_scale + 1.0,
                target=(0.0, 0.0, 0.0),
            )
            self.homed = True

    def move_to(
        self,
        x: float | None = None,
        y: float | None = None,
        z: float | None = None,
        feed_mm_min: float | None = None,
        timeout: float | None = None,
    ) -> Vec3:
        with self._op_lock:
            self.ready()
            self._check_alarm()
            if not self.homed:
                raise MotionFault(self.name, "gantry is not homed (power-up, reboot or alarm); home it first")
            self.status()
            current = self.last_pos
            target: Vec3 = tuple(
                c if v is None else float(v) for v, c in zip((x, y, z), current, strict=False)
            )  # type: ignore
            for i, (lo, hi) in enumerate(self._limits()):
                if not lo - 1e-9 <= target[i] <= hi + 1e-9:
                    raise LimitError(
                        self.name,
                        f"{AXES[i]}={target[i]:.3f} mm is outside the soft limits "
                        f"[{lo:g}, {hi:g}] mm; nothing was sent",
                    )
            feed = feed_mm_min or self.options.feed_mm_min
            expected = self.estimate_move_s(current, target, feed) * self.options.time_scale
            budget = expected * self.options.timeout_factor + self.options.timeout_margin_s
            if timeout is not None:
                if timeout < expected:
                    raise DeviceTimeout(
                        self.name,
                        f"the move needs about {expected:.1f} s, more than the "
                        f"{timeout:.1f} s allowed; nothing was sent",
                    )
                budget = min(budget, timeout)
            self.confirmed = None
            self._target = target
            self._run_motion(
                "MOVE", {"x": target[0], "y": target[1], "z": target[2], "f": feed}, budget, target
            )
            self.moves += 1
            return self.confirmed  # type: ignore[return-value]

    def _check_alarm(self) -> None:
        if self.alarm:
            raise self._alarm_error()

    def _run_motion(self, verb: str, args: dict[str, Any], budget: float, target: Vec3) -> None:
        rid, _ = self.client.request_with_id(verb, None, **args)  # refused: nothing moves, nothing to stop
        try:
            self._follow(rid, budget)
            self._confirm(target)
        except DeviceError as exc:
            if not isinstance(exc, (MotionFault, DeviceDisconnected)):
                self._stop_quietly()
            self.last_error = str(exc)
            raise

    def _follow(self, rid: int, budget: float) -> None:
        end = time.monotonic() + budget
        last = time.monotonic()
        while rid not in self._done_ids:
            if self.alarm:
                raise self._alarm_error()
            st = self.status()
            now = time.monotonic()
            if self.alarm or st.get("state") == "alarm":
                self.alarm = self.alarm or reply_number(self.name, st, "alarm", int, 0) or UNKNOWN_ALARM
                raise self._alarm_error()
            if st.get("state") == "hold":
                end += now - last  # held on purpose: the deadline waits too
            elif st.get("state") == "idle" and rid not in self._done_ids:
                # idle without DONE: the event may have been lost or the move was stopped; the
                # position decides (confirmed below or refused there)
                return
            last = now
            if now > end:
                raise DeviceTimeout(
                    self.name,
                    f"move did not finish within {budget:.2f} s "
                    f"(state {st.get('state')}, at {st.get('pos')})",
                )
            with self._cond:
                self._cond.wait_for(lambda: rid in self._done_ids or self.alarm, self.options.status_poll_s)
        self._done_ids.discard(rid)

    def _confirm(self, target: Vec3) -> None:
        st = self.status()
        if st.get("state") != "idle":
            raise MotionFault(self.name, f"expected idle after the move, board reports {st.get('state')}")
        pos = self.last_pos
        err = max(abs(p - t) for p, t in zip(pos, target, strict=False))
        if err > self.options.position_tolerance_mm:
            raise MotionFault(self.name, f"stopped at {pos} mm, {err:.3f} mm from the target {target}")
        self.confirmed = pos

    # -- control ------------------------------------------------------------------------------
    def feed_hold(self) -> None:
        self.request("HOLD")

    def resume(self, timeout: float = 5.0) -> None:
        """``RESUME``, once the hold has come to rest (the board ignores it while still decelerating)."""
        end = time.monotonic() + timeout
        last = None
        while time.monotonic() < end:
            st = self.status()
            if st.get("state") != "hold" or st.get("pos") == last:
                break
            last = st.get("pos")
            time.sleep(self.options.status_poll_s)
        self.request("RESUME")

    def clear_alarm(self) -> None:
        """``CLEAR`` the board's alarm; a lost position still needs ``home()``."""
        with self._op_lock:
            self.ready()
            self.request("CLEAR")
            self.alarm = None

    def recover(self) -> None:
        """After an alarm or a fault: clear, then home (the board considers the position lost)."""
        with self._op_lock:
            self.clear_alarm()
            self.home()

    def jog(
        self, dx: float = 0.0, dy: float = 0.0, dz: float = 0.0, feed_mm_min: float | None = None
    ) -> Vec3:
        """A relative move (the MCU protocol has no jog mode), within the soft limits; arrival confirmed."""
        with self._op_lock:
            self.ready()
            self.status()
            x, y, z = (p + d for p, d in zip(self.last_pos, (dx, dy, dz), strict=False))
            return self.move_to(x, y, z, feed_mm_min=feed_mm_min)

    def commands(self) -> list[CommandSpec]:
        return [
            CommandSpec("recover", "CLEAR the alarm, then HOME", lambda a: self.recover(), clears_alarm=True),
            CommandSpec(
                "unlock",
                "CLEAR the alarm without homing (moves stay refused until homed)",
                lambda a: self.clear_alarm(),
                clears_alarm=True,
            ),
            CommandSpec(
                "home",
                "HOME (after an alarm: CLEAR first)",
                lambda a: self.recover() if self.alarm else self.home(),
                clears_alarm=True,
            ),
            *stage_motion_commands(
                self,
                jog="Relative move, within the soft limits",
                jog_cancel="STOP the jog (controlled deceleration)",
                feed_hold="HOLD: decelerate and hold",
                resume="RESUME once the hold has come to rest",
            ),
        ]

    def jog_cancel(self) -> None:
        self.stop()

    def _stop_quietly(self) -> None:
        try:
            self.client.request("STOP", timeout=min(0.5, self.options.reply_timeout_s))
        except DeviceError:
            pass
        self.confirmed = None

    def stop(self) -> None:
        self._stop_quietly()

    def _safe(self) -> None:
        if self.link.is_open:
            self._stop_quietly()

    # -- reports ------------------------------------------------------------------------------
    def pose(self) -> dict[str, Any]:
        pos = self.confirmed or self.last_pos or (math.nan, math.nan, math.nan)
        return {
            "x_mm": pos[0],
            "y_mm": pos[1],
            "z_mm": pos[2],
            "confirmed": self.confirmed is not None,
            "target_mm": list(self._target) if self._target else None,
        }

    def probe_state(self) -> dict[str, Any]:
        st = self.status()
        return {
            "state": st.get("state"),
            "position_mm": list(self.last_pos),
            "homed": st.get("homed") == "1",
            "alarm": reply_number(self.name, st, "alarm", int, 0),
        }

    def health(self) -> dict[str, Any]:
        return {
            **super().health(),
            "state": self.state,
            "homed": self.homed,
            "alarm": self.alarm,
            "alarm_text": None if not self.alarm else ALARMS.get(self.alarm, "unknown alarm"),
            "clear_with": ["unlock", "home", "recover"] if self.alarm else [],
            "moves": self.moves,
        }
