"""Emulators of PhenoRig's own MCU boards (``docs/mcu_protocol.md``): gantry, turntable, strobe, sensor.

``mcusim://<name>?board=gantry&time_scale=0.01`` (``board`` = gantry | turntable | strobe | sensor).
A native-USB board does not reset when the port opens: state (position, homed) persists across opens;
an unplug is a power loss. At power-up the board sends ``! HELLO ...`` after ``late_banner_s`` and ignores
requests until then.
"""

from __future__ import annotations

import math
import threading
import time
import zlib
from typing import Any

from agent.drivers.fake_firmware.base import Board, SimPort
from agent.drivers.fake_firmware.grbl import Segment
from agent.drivers.mcu_protocol import PROTOCOL_VERSION, decode, encode, format_value

FIRMWARE = "1.3.0"
TICK_S = 0.002


class McuBoard(Board):
    kind = "generic"

    def __init__(self, name: str, params: dict[str, str]):
        super().__init__(name, params)
        self.requests: list[str] = []
        self.error_any = False  # error_next hits any request (set by error_mid_move)
        self.rx = bytearray()
        self._stop = threading.Event()
        self._power_up()
        self._thread = threading.Thread(target=self._run, name=f"mcu-{name}", daemon=True)
        self._thread.start()

    def _power_up(self) -> None:
        self.boot_at = time.monotonic() + self.faults.late_banner_s
        self.booted = False
        self.reset_state()

    def reset_state(self) -> None:
        """Volatile state at power-up (override)."""

    def power_off(self) -> None:
        self.booted = False

    def replug(self) -> None:
        with self.lock:
            super().replug()
            self._power_up()

    def shutdown(self) -> None:
        self._stop.set()

    def hello_args(self) -> dict[str, Any]:
        return {
            "proto": PROTOCOL_VERSION,
            "board": self.kind,
            "fw": FIRMWARE,
            "uid": f"{zlib.crc32(self.name.encode()):08X}",
        }

    # -- framing ------------------------------------------------------------------------------
    def send_frame(
        self, rid: int | str, word: str, args: dict[str, Any] | None = None, text: str = ""
    ) -> None:
        parts = [str(rid), word]
        parts += [f"{k}={format_value(v)}" for k, v in (args or {}).items()]
        if text:
            parts.append(text)
        self.send_raw(self._apply_faults(encode(" ".join(parts))))

    def event(self, name: str, **args: Any) -> None:
        self.send_frame("!", name, args)

    def receive(self, data: bytes) -> None:
        with self.lock:
            self.rx_log.append(data)
            if not self.booted:
                return
            self.rx += data
            while b"\n" in self.rx:
                idx = self.rx.index(b"\n")
                line = bytes(self.rx[:idx])
                del self.rx[: idx + 1]
                self._handle(line)

    def _handle(self, line: bytes) -> None:
        try:
            frame = decode(line)
        except (ValueError, UnicodeDecodeError):
            rid = line.split(b" ", 1)[0]
            self.send_frame(
                rid.decode("ascii", "replace") if rid.isdigit() else "0", "ERR", text="1 bad_frame"
            )
            return
        if frame.rid is None:
            return
        self.requests.append(frame.word)
        if self.faults.error_next and (
            self.error_any or frame.word not in ("HELLO", "STATUS", "STOP", "OFF")
        ):
            code, self.faults.error_next = self.faults.error_next, 0
            self.error_any = False
            self.send_frame(frame.rid, "ERR", text=f"{code} injected")
            return
        if frame.word == "HELLO":
            self.send_frame(frame.rid, "OK", self.hello_args())
            return
        if frame.word == "PING":
            self.send_frame(frame.rid, "OK", {"t_us": self.clock_us()})
            return
        try:
            reply = self.handle(frame.word, frame.args, frame.rid)
        except BoardError as exc:
            self.send_frame(frame.rid, "ERR", text=f"{exc.code} {exc.text}")
            return
        except (KeyError, ValueError) as exc:
            self.send_frame(frame.rid, "ERR", text=f"3 bad_argument:{str(exc).replace(' ', '_')[:40]}")
            return
        if reply is not None:
            self.send_frame(frame.rid, "OK", reply)

    def handle(self, verb: str, args: dict[str, str], rid: int) -> dict[str, Any] | None:
        raise BoardError(2, "unknown_verb")

    def clock_us(self) -> int:
        return int(self.now() * 1e6)

    # -- loop ---------------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.wait(TICK_S):
            with self.lock:
                if self.unplugged:
                    continue
                if not self.booted:
                    if time.monotonic() >= self.boot_at:
                        self.booted = True
                        self.event("HELLO", **self.hello_args())
                    continue
                self.tick()

    def tick(self) -> None:
        pass

    def mid_move_faults(self, where: Any) -> bool:
        """Shared mid-move knobs; returns True when the move was interrupted."""
        f = self.faults
        if f.error_mid_move:  # the next request (the driver's STATUS poll) is refused; motion goes on
            f.error_next, f.error_mid_move = f.error_mid_move, 0
            self.error_any = True
            return False
        if f.alarm_mid_move:
            code, f.alarm_mid_move = f.alarm_mid_move, 0
            self.alarm(code)
            return True
        if f.disconnect_mid_move:
            f.disconnect_mid_move = False
            self.halt()
            self.unplug()  # under the board lock (re-entrant): no reply can slip out in between
            return True
        if f.hang_mid_move:
            f.hang_mid_move = False
            f.silent = True
        return False

    def alarm(self, code: int) -> None:
        self.halt()
        self.alarm_code = code
        self.event(
            "ALARM", code=code, text={1: "limit_switch", 2: "stall", 3: "driver_fault"}.get(code, "fault")
        )

    def halt(self) -> None:
        pass


class BoardError(Exception):
    def __init__(self, code: int, text: str):
        self.code = code
        self.text = text


# -- gantry -----------------------------------------------------------------------------------
class GantryBoard(McuBoard):
    kind = "gantry"

    def __init__(self, name: str, params: dict[str, str]):
        self.travel = tuple(float(v) for v in params.get("travel", "500,500,200").split(","))
        self.vmax = float(params.get("vmax", 6000.0))  # mm/min
        self.accel = float(params.get("accel", 800.0))  # mm/s^2
        super().__init__(name, params)

    def reset_state(self) -> None:
        self.pos = [0.0, 0.0, 0.0]
        self.homed = False
        self.segment: Segment | None = None
        self.hold_segment: Segment | None = None
        self.held = False
        self.state = "idle"
        self.move_rid: int | None = None
        self.homing_until: float | None = None
        self.alarm_code = 0
        self.fault_fired = False

    def current(self) -> list[float]:
        seg = self.segment or self.hold_segment
        return seg.position(self.now()) if seg is not None else list(self.pos)

    def halt(self) -> None:
        self.pos = self.current()
        self.segment = None
        self.hold_segment = None
        self.homing_until = None
        self.held = False
        self.state = "alarm"
        self.homed = False

    def handle(self, verb: str, args: dict[str, str], rid: int) -> dict[str, Any] | None:
        if verb == "STATUS":
            return {
                "state": self.state,
                "pos": [round(p, 3) for p in self.current()],
                "homed": self.homed,
                "alarm": self.alarm_code,
            }
        if verb == "CONFIG":
            return {"travel": self.travel, "vmax": self.vmax, "accel": self.accel}
        if verb == "STOP":
            self.pos = self.current()
            if self.segment is not None:  # controlled stop: decelerate, then idle
                self._begin_hold()
            self.held = False
            self.move_rid = None
            if self.state != "alarm":
                self.state = "stopping" if self.hold_segment else "idle"
            return {}
        if verb == "CLEAR":
            self.alarm_code = 0
            if self.state == "alarm":
                self.state = "idle"
            return {"homed": self.homed}
        if self.state == "alarm":
            raise BoardError(7, "alarm_active")
        if verb == "HOLD":
            if self.state == "moving":
                self._begin_hold()
                self.held = True
                self.state = "hold"
            return {}
        if verb == "RESUME":
            if self.state == "hold" and self.hold_segment is None:
                self.held = False
                self.segment = Segment(self.pos, self.target, self.feed / 60.0, self.accel, self.now())
                self.state = "moving"
            return {}
        if self.state != "idle":
            raise BoardError(4, "busy")
        if verb == "HOME":
            self.state = "homing"
            self.homing_until = time.monotonic() + self.real(
                max(self.travel) / (self.vmax / 60.0) * 0.5 + 0.5
            )
            self.move_rid = rid
            return {}
        if verb == "MOVE":
            if not self.homed:
                raise BoardError(5, "not_homed")
            target = [float(args.get(a, p)) for a, p in zip("xyz", self.current(), strict=False)]
            for t, limit in zip(target, self.travel, strict=False):
                if not -1e-6 <= t <= limit + 1e-6:
                    raise BoardError(6, "out_of_travel")
            self.feed = min(float(args.get("f", self.vmax)), self.vmax)
            self.target = tuple(target)
            self.segment = Segment(self.pos, self.target, self.feed / 60.0, self.accel, self.now())
            self.state = "moving"
            self.move_rid = rid
            self.fault_fired = False
            return {}
        raise BoardError(2, "unknown_verb")

    def _begin_hold(self) -> None:
        seg = self.segment
        t = self.now()
        s, v = seg.state_at(t)
        here = seg.position(t)
        stop = min(seg.length - s, v * v / (2 * self.accel))
        self.hold_segment = Segment(
            here, tuple(p + u * stop for p, u in zip(here, seg.unit, strict=False)), v, self.accel, t, v0=v
        )
        self.segment = None

    def tick(self) -> None:
        t = self.now()
        if self.homing_until is not None and time.monotonic() >= self.homing_until:
            self.homing_until = None
            self.pos = [0.0, 0.0, 0.0]
            self.homed = True
            self.state = "idle"
            self.event("HOMED", id=self.move_rid, pos=self.pos)
        if self.hold_segment is not None and self.hold_segment.done(t):
            self.pos = list(self.hold_segment.target)
            self.hold_segment = None
            if self.state == "stopping":
                self.state = "idle"
        seg = self.segment
        if seg is None:
            return
        if not self.fault_fired and seg.duration > 0 and (t - seg.t0) / seg.duration >= 0.5:
            self.fault_fired = True
            if self.mid_move_faults(seg):
                return
        if seg.done(t):
            self.pos = list(seg.target)
            self.segment = None
            self.state = "idle"
            self.event("DONE", id=self.move_rid, pos=[round(p, 3) for p in self.pos])


# -- turntable --------------------------------------------------------------------------------
class TurntableBoard(McuBoard):
    kind = "turntable"

    def __init__(self, name: str, params: dict[str, str]):
        self.steps_rev = int(params.get("steps_rev", 200))
        self.microstep = int(params.get("microstep", 16))
        self.has_index = params.get("index", "1") == "1"
        self.max_rate = float(params.get("rate", 3200.0))  # microsteps/s
        self.accel = float(params.get("accel", 6400.0))  # microsteps/s^2
        self.slip_steps = int(params.get("slip", 0))  # encoder disagrees by this much after a move
        super().__init__(name, params)

    def reset_state(self) -> None:
        self.pos = 0.0  # microsteps
        self.offset = 1234  # the index is somewhere unknown until homed
        self.indexed = False
        self.segment: Segment | None = None
        self.state = "idle"
        self.move_rid = None
        self.alarm_code = 0
        self.fault_fired = False
        self.homing = False

    def current(self) -> float:
        return self.segment.position(self.now())[0] if self.segment else self.pos

    def halt(self) -> None:
        self.pos = self.current()
        self.segment = None
        self.state = "alarm"
        self.indexed = False

    def handle(self, verb: str, args: dict[str, str], rid: int) -> dict[str, Any] | None:
        if verb == "STATUS":
            pos = round(self.current())
            return {
                "state": self.state,
                "pos": pos,
                "enc": pos + (self.slip_steps if self.state == "idle" else 0),
                "indexed": self.indexed,
                "alarm": self.alarm_code,
            }
        if verb == "CONFIG":
            return {"steps_rev": self.steps_rev, "microstep": self.microstep, "index": self.has_index}
        if verb == "STOP":
            self.pos = round(self.current())
            self.segment = None
            if self.state != "alarm":
                self.state = "idle"
            return {}
        if verb == "CLEAR":
            self.alarm_code = 0
            self.state = "idle" if self.state == "alarm" else self.state
            return {}
        if self.state == "alarm":
            raise BoardError(7, "alarm_active")
        if self.state != "idle":
            raise BoardError(4, "busy")
        if verb == "HOME":
            if not self.has_index:
                raise BoardError(3, "no_index_sensor")
            # turn forward to the index mark, then call that zero
            rev = self.steps_rev * self.microstep
            to_index = (-(self.pos + self.offset)) % rev
            self._start(self.pos + to_index, rid, homing=True)
            return {}
        if verb == "MOVE":
            target = int(args["pos"])
            rate = min(float(args.get("rate", self.max_rate)), self.max_rate)
            self._start(float(target), rid, rate=rate)
            return {}
        raise BoardError(2, "unknown_verb")

    def _start(self, target: float, rid: int, homing: bool = False, rate: float | None = None) -> None:
        self.segment = Segment(
            [self.pos, 0, 0], (target, 0, 0), rate or self.max_rate, self.accel, self.now()
        )
        self.state = "homing" if homing else "moving"
        self.homing = homing
        self.move_rid = rid
        self.fault_fired = False

    def tick(self) -> None:
        seg = self.segment
        if seg is None:
            return
        t = self.now()
        if (
            not self.fault_fired
            and not self.homing
            and seg.duration > 0
            and (t - seg.t0) / seg.duration >= 0.5
        ):
            self.fault_fired = True
            if self.mid_move_faults(seg):
                return
        if seg.done(t):
            self.pos = float(round(seg.target[0]))
            self.segment = None
            self.state = "idle"
            if self.homing:
                self.offset = 0
                self.pos = 0.0
                self.indexed = True
                self.event("HOMED", id=self.move_rid, pos=0)
            else:
                self.event("DONE", id=self.move_rid, pos=int(self.pos), enc=int(self.pos) + self.slip_steps)


# -- strobe / trigger controller --------------------------------------------------------------
class StrobeBoard(McuBoard):
    kind = "strobe"

    def __init__(self, name: str, params: dict[str, str]):
        self.channels = int(params.get("channels", 2))
        self.triggers = int(params.get("triggers", 2))
        self.max_duty = float(params.get("max_duty", 0.10))
        self.max_pulse_us = float(params.get("max_pulse_us", 10000))
        super().__init__(name, params)

    def reset_state(self) -> None:
        self.armed: dict[str, Any] | None = None
        self.lit: set[int] = set()
        self.pulses: list[tuple[int, int, float]] = []  # (channel, start_us, width_us)
        self.lit_until: float | None = None

    def duty(self, extra_us: float = 0.0) -> float:
        now = self.clock_us()
        on = sum(w for ch, t, w in self.pulses if now - t < 1_000_000 and ch == 1) + extra_us
        return on / 1e6

    def handle(self, verb: str, args: dict[str, str], rid: int) -> dict[str, Any] | None:
        if verb == "STATUS":
            return {
                "state": "armed" if self.armed else "idle",
                "lit": ",".join(map(str, sorted(self.lit))) or "0",
                "duty": round(self.duty(), 4),
            }
        if verb == "CONFIG":
            return {
                "channels": self.channels,
                "triggers": self.triggers,
                "max_duty": self.max_duty,
                "max_pulse_us": self.max_pulse_us,
            }
        if verb in ("OFF", "STOP"):
            self.armed = None
            self.lit.clear()
            self.lit_until = None
            return {}
        if verb == "ARM":
            chans = [int(c) for c in args["ch"].split(",")]
            trig = [int(c) for c in args.get("trig", "0").split(",") if c != "0"]
            pulse = float(args["pulse_us"])
            delay = float(args.get("delay_us", 0))
            if any(not 1 <= c <= self.channels for c in chans) or any(
                not 1 <= c <= self.triggers for c in trig
            ):
                raise BoardError(6, "no_such_channel")
            if not 0 < pulse <= self.max_pulse_us:
                raise BoardError(6, "pulse_width")
            self.armed = {
                "ch": chans,
                "trig": trig,
                "pulse": pulse,
                "delay": delay,
                "trig_us": float(args.get("trig_us", 100)),
            }
            return {}
        if verb == "FIRE":
            if not self.armed:
                raise BoardError(9, "not_armed")
            a = self.armed
            if self.duty(a["pulse"]) > self.max_duty:
                raise BoardError(8, "duty_cycle")
            t0 = self.clock_us()
            start = t0 + int(a["delay"])
            for ch in a["ch"]:
                self.pulses.append((ch, start, a["pulse"]))
            self.pulses = [p for p in self.pulses if t0 - p[1] < 2_000_000]
            self.lit = set(a["ch"])
            self.lit_until = time.monotonic() + self.real((a["delay"] + a["pulse"]) / 1e6)
            strobes = [f"{ch}:{start}:{a['pulse']:g}" for ch in a["ch"]]
            trigs = [f"{tr}:{t0}:{a['trig_us']:g}" for tr in a["trig"]]
            self.armed = None  # one shot
            return {"t_us": t0, "strobe": "/".join(strobes) or "0", "trig": "/".join(trigs) or "0"}
        raise BoardError(2, "unknown_verb")

    def tick(self) -> None:
        if self.lit_until is not None and time.monotonic() >= self.lit_until:
            self.lit.clear()
            self.lit_until = None


# -- environment sensor -----------------------------------------------------------------------
class SensorBoard(McuBoard):
    kind = "sensor"

    def __init__(self, name: str, params: dict[str, str]):
        self.air_c = float(params.get("air_c", 22.5))
        self.rh = float(params.get("rh", 55.0))
        self.lux = float(params.get("lux", 800.0))
        super().__init__(name, params)

    def handle(self, verb: str, args: dict[str, str], rid: int) -> dict[str, Any] | None:
        if verb == "STATUS":
            return {"state": "idle"}
        if verb == "READ":
            wobble = 0.05 * math.sin(self.now() / 60.0)  # slow drift, deterministic
            return {
                "t": round(self.air_c + wobble, 2),
                "rh": round(self.rh, 1),
                "lux": round(self.lux, 0),
                "age_ms": 20,
            }
        if verb == "STOP":
            return {}
        raise BoardError(2, "unknown_verb")


BOARD_KINDS: dict[str, type[McuBoard]] = {
    "gantry": GantryBoard,
    "turntable": TurntableBoard,
    "strobe": StrobeBoard,
    "sensor": SensorBoard,
}


def _make_board(name: str, params: dict[str, str]) -> McuBoard:
    kind = params.get("board", "gantry")
    if kind not in BOARD_KINDS:
        raise ValueError(f"unknown MCU board kind {kind!r}; kinds: {', '.join(BOARD_KINDS)}")
    return BOARD_KINDS[kind](name, params)


class Serial(SimPort):
    """``mcusim://<name>?board=gantry|turntable|strobe|sensor&time_scale=...`` opens that emulated board."""

    scheme = "mcusim"
    board_class = staticmethod(_make_board)  # type: ignore[assignment]
