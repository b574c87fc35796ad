"""GRBL 1.1 gantry driver (``grbl.gantry``), written against GRBL 1.1's interface documentation.

Connection: wait for the banner (the Arduino resets when the port opens); if none comes, send a soft
reset (0x18) and wait again; ``$I`` must report a 1.1 version; ``$$`` is read and checked against the
config (steps/mm, max travel, homing enabled). ``$X`` unlock is sent only when the config allows it.

Streaming: character counting against GRBL's 128-byte receive buffer (a line is sent only when every
unacknowledged byte plus the new line fits). A reader thread sorts what GRBL sends: ``ok``/``error:N``
complete the oldest outstanding line, ``<...>`` status reports (every 1.1 field parsed), ``ALARM:N``,
``[MSG:]``/``[GC:]``/``[VER:]``/``[OPT:]`` and other push messages, the banner (a reset happened).

Moves: soft limits from the config are checked before anything is sent; a move is ``G53 G1`` in machine
coordinates; ``ok`` only means the line was accepted, so the planner is drained with ``G4 P0`` and arrival
is confirmed from a fresh ``?`` status report: ``Idle`` at the target within tolerance. The move's deadline
comes from distance, feed, per-axis rate and acceleration (time spent in feed hold does not count).

Coordinates: the stage interface is millimetres from the stage origin; GRBL homes to the positive end of
each axis and its machine space runs ``[-max_travel, 0]``, so by default stage = machine + max_travel
(``origin_mpos`` sets where the stage origin lies in machine coordinates). The default soft limits keep
the pull-off distance (``$27``) away from the homing switch: the end of travel at the switch is where the
switch trips, and a move there is a hard-limit alarm.

Alarms and resets, on GRBL 1.1's real timing: after ``ALARM:1``/``ALARM:2`` GRBL waits 500 ms
(``report_alarm_message()``), discards any reset received meanwhile and prints ``[MSG:Reset to
continue]``; only a reset after that message is taken. ``recover()`` waits for the message (and sends the
reset again if no banner follows). After a reset GRBL still answers ``ok`` for the line it was running
(the ``G4 P0`` behind a move): every line outstanding at a reset or alarm is failed there and then, and
replies that arrive before the next banner are recognised as theirs, never as "planner drained".
Homing: GRBL homes Z, then X and Y, at ``$25`` capped by each axis' ``$110``-``$112``; the timeout comes
from that, and a homing (or any) timeout ends in feed hold + reset so nothing keeps moving.

Modules: ``grbl_protocol`` (codes, errors, parsers; names re-exported here), ``grbl_stream`` (reader
thread and character-counted sending, a mixin), this one (options, connection, moves, alarms).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from typing import Any

import structlog
from pydantic import BaseModel, ConfigDict, Field

from agent.drivers.base import CommandSpec, Role, SafeStateMixin, stage_motion_commands
from agent.drivers.grbl_protocol import (  # noqa: F401  (re-exported: agent.drivers.grbl stays the import path)
    ALARM_MEANINGS,
    AXES,
    BANNER_RE,
    ERROR_MEANINGS,
    HOMING_CYCLES,
    LINE_BUFFER_BYTES,
    LOCKING_ALARMS,
    POSITION_KEPT_ALARMS,
    PUSH_RE,
    RESET_RETRY_S,
    RX_BUFFER_BYTES,
    SETTING_RE,
    STARTUP_RE,
    GrblAlarm,
    GrblError,
    GrblJogLimit,
    GrblSoftLimitAlarm,
    GrblStatus,
    _floats,
    grbl_alarm,
    grbl_error,
    parse_status,
    stored_chars,
)
from agent.drivers.grbl_stream import GrblStream, _Pending
from agent.drivers.serial_link import ReconnectPolicy, SerialLink
from agent.errors import (
    DeviceDisconnected,
    DeviceError,
    DeviceRejected,
    DeviceTimeout,
    LimitError,
    MotionFault,
    ProtocolError,
)

log = structlog.get_logger("phenorig.grbl")


# -- options ----------------------------------------------------------------------------------
Vec3 = tuple[float, float, float]


class GrblGantryOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    port: str = Field(description="serial port path or URL, e.g. /dev/ttyUSB0 or grblsim://gantry1")
    baudrate: int = Field(default=115200, ge=300, le=4_000_000)
    max_travel_mm: Vec3 = Field(description="must match GRBL's $130-$132")
    steps_per_mm: Vec3 | None = Field(default=None, description="checked against $100-$102 when given")
    homing_enabled: bool = Field(default=True, description="checked against $22")
    soft_limits_mm: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] | None = Field(
        default=None, description="allowed stage range per axis; default 0..max_travel"
    )
    origin_mpos: Vec3 | None = Field(
        default=None, description="machine position of the stage origin; default -max_travel (homing to +)"
    )
    feed_mm_min: float = Field(
        default=3000.0, gt=0, le=100_000, description="feed when a move does not give one"
    )
    allow_unlock: bool = Field(default=False, description="may send $X to leave an alarm without homing")
    position_tolerance_mm: float = Field(default=0.01, gt=0, le=10)
    status_poll_s: float = Field(default=0.2, gt=0, le=5, description="'?' rate while moving (GRBL: <=5 Hz)")
    status_timeout_s: float = Field(default=1.0, gt=0, le=60, description="silence after '?' that is a fault")
    reply_timeout_s: float = Field(default=2.0, gt=0, le=600, description="for ok/error to an ordinary line")
    banner_timeout_s: float = Field(default=3.0, gt=0, le=600)
    home_timeout_s: float | None = Field(
        default=None, gt=0, le=3600, description="default: from travel, $24/$25/$27 and $110-$112, Z then XY"
    )
    alarm_report_s: float = Field(
        default=1.5, gt=0, le=10, description="wait for [MSG:Reset to continue] after ALARM:1/2"
    )
    timeout_factor: float = Field(default=1.5, ge=1.0, le=100)
    timeout_margin_s: float = Field(default=2.0, ge=0, le=600)
    time_scale: float = Field(default=1.0, gt=0, le=1.0, description="scales motion timeouts (emulator)")
    reconnect: ReconnectPolicy = ReconnectPolicy.NEVER
    traffic_log: str | None = None
    write_timeout_s: float = Field(default=1.0, gt=0, le=600)


class GrblGantry(GrblStream, SafeStateMixin):
    role = Role.STAGE
    Options = GrblGantryOptions
    kind = "grbl.gantry"

    def __init__(self, name: str, options: GrblGantryOptions, ctx: Any = None):
        self.name = name
        self.options = options
        self.link = SerialLink(
            name,
            options.port,
            options.baudrate,
            write_timeout_s=options.write_timeout_s,
            traffic_log=options.traffic_log,
        )
        self.version: str | None = None
        self.build_options: str | None = None
        self.settings: dict[int, float] = {}
        self.messages: deque[str] = deque(maxlen=100)
        self.status: GrblStatus | None = None
        self.wco: tuple[float, ...] | None = None  # unknown until a report carries WCO
        self.homed = False
        self.alarm: int | None = None
        self.alarm_at: float | None = None  # monotonic time the last ALARM line arrived
        self.confirmed: tuple[float, float, float] | None = None
        self.moves = 0
        self.faults = 0
        self._target: tuple[float, float, float] | None = None
        self._pending: deque[_Pending] = deque()
        self._cond = threading.Condition()
        self._status_seq = 0
        self._banners = 0
        self._lock_msgs = 0  # "[MSG:Reset to continue]" lines seen
        self._lock_msgs_at_alarm = 0
        self._orphan_replies = False  # replies before the next banner belong to lines a reset aborted
        self.orphans = 0
        self.recoveries: list[dict[str, Any]] = []  # what recover()/unlock() did, for status and benches
        self._fault: DeviceError | None = None
        self._reader: threading.Thread | None = None
        self._reader_stop = threading.Event()
        self._op_lock = threading.RLock()
        self._synced = False
        self._open = False

    # -- coordinates --------------------------------------------------------------------------
    @property
    def _origin(self) -> Vec3:
        if self.options.origin_mpos is not None:
            return self.options.origin_mpos
        return tuple(-t for t in self.options.max_travel_mm)  # type: ignore[return-value]

    def _to_machine(self, stage: Vec3) -> Vec3:
        return tuple(s + o for s, o in zip(stage, self._origin, strict=False))  # type: ignore[return-value]

    def _to_stage(self, machine: tuple[float, ...]) -> Vec3:
        return tuple(round(m - o, 4) for m, o in zip(machine, self._origin, strict=False))  # type: ignore[return-value]

    def _limits(self) -> list[tuple[float, float]]:
        if self.options.soft_limits_mm is not None:
            return [tuple(r) for r in self.options.soft_limits_mm]
        margin = self.switch_margin_mm()
        out = []
        for i, travel in enumerate(self.options.max_travel_mm):
            lo, hi = sorted(self._to_stage_axis(i, m) for m in (-travel, 0.0))
            if self._switch_at_negative_end(i):
                lo += margin
            else:
                hi -= margin
            out.append((round(lo, 4), round(hi, 4)))
        return out

    def switch_margin_mm(self) -> float:
        """Distance kept from the homing switch: at least GRBL's pull-off ($27)."""
        return max(float(self.settings.get(27, 1.0)), 0.1)

    def _switch_at_negative_end(self, axis: int) -> bool:
        return bool(int(self.settings.get(23, 0)) >> axis & 1)  # $23 homing direction invert mask

    def _to_stage_axis(self, axis: int, machine: float) -> float:
        return machine - self._origin[axis]

    # -- lifecycle ----------------------------------------------------------------------------
    def open(self) -> None:
        with self._op_lock:
            self._connect()
            self._open = True

    def _connect(self) -> None:
        self._stop_reader()
        banners_before = self._banners
        self._synced = False
        self.wco = None
        self.link.open()
        self._fault = None
        with self._cond:
            self._pending.clear()
        self._reader_stop.clear()
        self._reader = threading.Thread(target=self._read_loop, name=f"grbl-{self.name}", daemon=True)
        self._reader.start()
        try:
            self._synchronise(banners_before)
        except Exception:
            self._stop_reader()
            self.link.close()
            raise

    def close(self) -> None:
        with self._op_lock:
            self._open = False
            self._stop_reader()
            self.link.close()

    def _stop_reader(self) -> None:
        self._reader_stop.set()
        t = self._reader
        if t is not None and t is not threading.current_thread():
            t.join(2.0)
        self._reader = None

    def _synchronise(self, banners_before: int) -> None:
        """Banner (or soft reset), version, settings, state."""
        if not self._wait_banner(self.options.banner_timeout_s, banners_before):
            log.info("no banner, sending soft reset", device=self.name)
            before_reset = self._banners
            self.link.write(b"\x18")
            if not self._wait_banner(self.options.banner_timeout_s, before_reset):
                raise DeviceTimeout(
                    self.name,
                    f"no GRBL banner within {self.options.banner_timeout_s:.1f} s "
                    f"after opening {self.options.port} and a soft reset "
                    f"(traffic: {self.link.recent_traffic()})",
                )
        lines = self.command("$I")
        for line in lines:
            if line.startswith("[VER:"):
                self.version = line[5:-1].rstrip(":").split(":")[0]
            elif line.startswith("[OPT:"):
                self.build_options = line[5:-1]
        if not self.version or not self.version.startswith("1.1"):
            raise ProtocolError(
                self.name,
                f"firmware reports version {self.version!r}; this driver speaks the GRBL 1.1 interface",
            )
        self.read_settings()
        self._validate_settings()
        status = self.query_status()
        self.alarm = None
        if status.state == "Alarm":
            self.homed = False
            if not self.options.homing_enabled and self.options.allow_unlock:
                self._unlock()
        else:
            # GRBL is out of alarm after a reset only if it was homed (or homing is off): position kept
            self.homed = self.homed or not self.options.homing_enabled
            self._setup_modes()

    def _wait_banner(self, timeout: float, since: int | None = None, despite_fault: bool = False) -> bool:
        def done() -> bool:
            if self._banners > start:
                return True
            if despite_fault:  # recovering: only a lost port ends the wait early
                return isinstance(self._fault, DeviceDisconnected)
            return self._fault is not None

        with self._cond:
            start = self._banners if since is None else since
            return self._cond.wait_for(done, timeout) and self._banners > start

    def _setup_modes(self) -> None:
        self.command("G21 G90")  # millimetres, absolute

    def parser_state(self) -> list[str]:
        """``$G``: the active modal words, e.g. ``['G0', 'G54', 'G17', 'G21', 'G90', 'G94', 'M5', ...]``."""
        for line in self.command("$G"):
            if line.startswith("[GC:"):
                return line[4:-1].split()
        raise ProtocolError(self.name, "$G returned no [GC:...] line")

    def read_settings(self) -> dict[int, float]:
        settings = {}
        for line in self.command("$$"):
            m = SETTING_RE.match(line)
            if m:
                settings[int(m.group(1))] = float(m.group(2))
        if not settings:
            raise ProtocolError(self.name, "$$ returned no settings")
        self.settings = settings
        return settings

    def _validate_settings(self) -> None:
        s = self.settings
        problems = []
        for i, axis in enumerate(AXES):
            travel = s.get(130 + i)
            if travel is None or abs(travel - self.options.max_travel_mm[i]) > 1e-3:
                problems.append(
                    f"${130 + i} (max travel {axis}) is {travel}, config says {self.options.max_travel_mm[i]}"
                )
            if self.options.steps_per_mm is not None:
                steps = s.get(100 + i)
                if steps is None or abs(steps - self.options.steps_per_mm[i]) > 1e-3:
                    problems.append(
                        f"${100 + i} ({axis} steps/mm) is {steps}, config says {self.options.steps_per_mm[i]}"
                    )
        if bool(s.get(22, 0)) != self.options.homing_enabled:
            problems.append(
                f"$22 (homing) is {s.get(22)}, config says homing_enabled={self.options.homing_enabled}"
            )
        if s.get(13, 0):
            problems.append("$13 (report inches) is on; this driver needs millimetre reports")
        if problems:
            raise DeviceRejected(
                self.name, "GRBL settings do not match the rig config: " + "; ".join(problems)
            )

    # -- operations ---------------------------------------------------------------------------
    def _ready(self) -> None:
        if not self._open:
            raise DeviceError(self.name, "gantry is not open")
        if self._fault is not None or not self.link.is_open:
            lost = isinstance(self._fault, DeviceDisconnected) or not self.link.is_open
            if lost and self.options.reconnect == ReconnectPolicy.IDLE:
                log.info("reconnecting between moves", device=self.name)
                self._connect()  # GRBL resets when the port opens: a homed machine will need homing
            else:
                raise self._fault or DeviceDisconnected(self.name, "serial port lost")

    def home(self, timeout: float | None = None) -> None:
        """``$H``. After an alarm or a fault the board is reset and resynchronised first."""
        with self._op_lock:
            if self._open and self.link.is_open and self._fault is not None and not self._lost():
                self._reset_and_resync()
            self._ready()
            if not self.options.homing_enabled:
                self.move_to(0.0, 0.0, 0.0, timeout=timeout)
                return
            timeout = timeout if timeout is not None else self._home_timeout()
            self.confirmed = None
            try:
                self._await(self.send_line("$H"), timeout, "$H homing")
            except DeviceTimeout:
                self._abort_now()  # GRBL would go on homing: hold (ignored while homing) and reset
                raise
            self.homed = True
            self.alarm = None
            self._setup_modes()
            self._confirm(self._to_stage(self._mpos(self.query_status())), homing=True)

    def _lost(self) -> bool:
        return isinstance(self._fault, DeviceDisconnected)

    def _home_timeout(self) -> float:
        """Worst case of GRBL's homing: per cycle (Z, then X and Y) a seek over 1.5 x max travel at $25
        capped by the axis' $110-$112, pull-off, a locate over 5 x pull-off at $24, pull-off again."""
        if self.options.home_timeout_s is not None:
            return self.options.home_timeout_s
        s = self.settings
        seek_feed = max(s.get(25, 500.0), 1.0)
        locate = max(s.get(24, 25.0), 1.0) / 60.0
        pulloff = s.get(27, 1.0)
        total = 0.0
        for cycle in HOMING_CYCLES:
            worst = 0.0
            for i in cycle:
                rate = min(seek_feed, max(s.get(110 + i, seek_feed), 1.0)) / 60.0
                accel = max(s.get(120 + i, 10.0), 1e-3)
                seek = 1.5 * self.options.max_travel_mm[i] / rate + 2 * pulloff / rate
                worst = max(worst, seek + 4 * rate / accel)  # four starts and stops
            total += worst + 5 * pulloff / locate
        return total * self.options.time_scale * self.options.timeout_factor + self.options.timeout_margin_s

    def unlock(self) -> None:
        """``$X``: leave an alarm without homing, only when the config allows it (after a limit alarm the
        board is reset first: GRBL takes nothing but a reset until then)."""
        with self._op_lock:
            if not self.options.allow_unlock:
                self._unlock()  # refuses with the reason
            started = time.monotonic()
            alarm, homed, opens = self.alarm, self.homed, self.link.opens
            if self._open and self.link.is_open and self._fault is not None and not self._lost():
                self._reset_and_resync()
            self._ready()
            self._unlock()
            # the position survives a soft-limit (or probe) alarm; after any other, home before moving
            kept = alarm in POSITION_KEPT_ALARMS and homed and self.link.opens == opens
            self.homed = self.homed or kept or not self.options.homing_enabled
            self._record("unlock", alarm, started)

    def _unlock(self) -> None:
        if not self.options.allow_unlock:
            raise DeviceRejected(
                self.name,
                "the rig config does not allow $X unlock (allow_unlock = false); home the gantry instead",
            )
        self.command("$X")
        self.alarm = None
        self._setup_modes()

    def recover(self) -> None:
        """After an alarm or a fault: soft reset, resynchronise, then home (or unlock if allowed)."""
        with self._op_lock:
            if not self._open:
                raise DeviceError(self.name, "gantry is not open")
            started = time.monotonic()
            alarm, homed, opens = self.alarm, self.homed, self.link.opens
            if not self.link.is_open:
                self._connect()
            else:
                self._reset_and_resync()
            if self.status is not None and self.status.state == "Alarm":
                kept = alarm in POSITION_KEPT_ALARMS and homed and self.link.opens == opens
                if self.options.homing_enabled and not (self.options.allow_unlock and kept):
                    self.home()
                else:
                    self._unlock()
                    self.homed = kept or not self.options.homing_enabled
            self._record("recover", alarm, started)

    def _record(self, action: str, alarm: int | None, started: float) -> None:
        entry = {"action": action, "alarm": alarm, "seconds": round(time.monotonic() - started, 3)}
        self.recoveries.append(entry)
        del self.recoveries[:-20]
        log.info("gantry recovered", device=self.name, **entry)

    def _reset_and_resync(self) -> None:
        """Soft reset on GRBL's real timing, then banner, version, settings and state again.

        After ALARM:1/2 a reset is only taken once ``[MSG:Reset to continue]`` has come (GRBL discards one
        received during its 500 ms alarm report); if no banner follows a reset, it is sent again."""
        before = self._banners
        self._fault = None
        if self.alarm in LOCKING_ALARMS:
            with self._cond:
                self._cond.wait_for(
                    lambda: self._lock_msgs > self._lock_msgs_at_alarm or self._lost(),
                    self.options.alarm_report_s,
                )
        end = time.monotonic() + self.options.banner_timeout_s + self.options.alarm_report_s
        resets = 0
        while True:
            self._send_reset()
            resets += 1
            wait = min(RESET_RETRY_S, max(0.0, end - time.monotonic()))
            # stale replies of the failed exchange may still arrive and fault the link: the banner
            # is the point from which the stream is in step again
            if self._wait_banner(wait, before, despite_fault=True):
                break
            if self._lost() or time.monotonic() >= end:
                self._check_fault()
                raise DeviceTimeout(
                    self.name,
                    f"no banner within {self.options.banner_timeout_s + self.options.alarm_report_s:.1f} s "
                    f"of {resets} soft reset(s)",
                )
            log.info("no banner after a soft reset, sending it again", device=self.name, resets=resets)
        self._fault = None
        self._synchronise(before)

    def _send_reset(self) -> None:
        """0x18. Lines outstanding now are aborted; replies GRBL still sends for them are expected."""
        with self._cond:
            aborted = MotionFault(self.name, "GRBL was reset; the outstanding lines were discarded")
            for p in self._pending:
                p.error = p.error or aborted
                p.done.set()
            self._pending.clear()
            self._orphan_replies = True
            self._cond.notify_all()
        self.link.write(b"\x18")

    def estimate_move_s(self, start: Vec3, target: Vec3, feed_mm_min: float) -> float:
        """Trapezoidal move time from distance, feed, each axis' max rate ($110-) and accel ($120-)."""
        delta = [b - a for a, b in zip(start, target, strict=False)]
        length = math.sqrt(sum(d * d for d in delta))
        if length == 0:
            return 0.0
        v = feed_mm_min / 60.0
        a = float("inf")
        for i, d in enumerate(delta):
            if abs(d) > 1e-9:
                v = min(v, self.settings.get(110 + i, feed_mm_min) / 60.0 * length / abs(d))
                a = min(a, self.settings.get(120 + i, 10.0) * length / abs(d))
        if v * v / a >= length:  # triangle profile: never reaches the feed
            return 2 * math.sqrt(length / a)
        return length / v + v / a

    def move_to(
        self,
        x: float | None = None,
        y: float | None = None,
        z: float | None = None,
        feed_mm_min: float | None = None,
        timeout: float | None = None,
    ) -> Vec3:
        with self._op_lock:
            self._ready()
            if self.options.homing_enabled and not self.homed:
                raise MotionFault(self.name, "gantry is not homed (power-up, reset or alarm); home it first")
            current = self._to_stage(self._mpos(self.query_status()))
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
            if timeout is not None and timeout < expected:
                raise DeviceTimeout(
                    self.name,
                    f"the move needs about {expected:.1f} s, more than the "
                    f"{timeout:.1f} s allowed; nothing was sent",
                )
            budget = min(budget, timeout) if timeout is not None else budget
            machine = self._to_machine(target)
            self.confirmed = None
            self._target = target
            words = " ".join(f"{a}{m:.3f}" for a, m in zip(AXES, machine, strict=False))
            try:
                self._await(self.send_line(f"G53 G1 {words} F{feed:.1f}"), self.options.reply_timeout_s)
                drained = self.send_line("G4 P0")  # its ok comes only when the planner is empty
                self._follow(drained, budget)
                return self._confirm(target)
            except DeviceError as exc:
                # never leave a move running behind an error: hold and flush (an alarm already stopped it)
                if not isinstance(exc, (GrblAlarm, DeviceDisconnected)):
                    self._stop_now()
                self.last_error = str(exc)
                raise

    def _follow(self, drained: _Pending, budget: float) -> None:
        """Poll status until the planner drains; time in feed hold extends the budget."""
        end = time.monotonic() + budget
        last = time.monotonic()
        while not drained.done.is_set():
            status = self.query_status()
            now = time.monotonic()
            if status.state in ("Hold", "Door"):
                end += now - last  # held: the move cannot progress, so that time does not count
            last = now
            if status.state == "Alarm":
                self._check_fault()
                raise MotionFault(self.name, "GRBL entered Alarm during the move")
            if now > end:
                self._stop_now()
                raise DeviceTimeout(
                    self.name,
                    f"move did not finish within {budget:.2f} s (state "
                    f"{status.state}, at {self._to_stage(self._mpos(status))})",
                )
            drained.done.wait(self.options.status_poll_s)
        if drained.error is not None:
            raise drained.error

    def _confirm(self, target: Vec3, homing: bool = False) -> Vec3:
        """Arrival: a fresh status report must say Idle at the target within tolerance."""
        status = self.query_status()
        if status.state != "Idle":
            raise MotionFault(self.name, f"expected Idle after the move, GRBL reports {status.state}")
        pos = self._to_stage(self._mpos(status))
        err = max(abs(p - t) for p, t in zip(pos, target, strict=False))
        if err > self.options.position_tolerance_mm:
            raise MotionFault(self.name, f"arrived at {pos} mm, {err:.3f} mm from the target {target}")
        self.confirmed = pos
        self.moves += 0 if homing else 1
        return pos

    def _mpos(self, status: GrblStatus) -> tuple[float, ...]:
        if status.mpos is None and self.wco is None:
            # WPos reports ($10 bit 0 clear): GRBL includes WCO only every 10-30 reports, so ask again
            for _ in range(40):
                status = self.query_status()
                if self.wco is not None:
                    break
        mpos = status.machine_position(self.wco)
        if mpos is None:
            raise ProtocolError(self.name, "GRBL reports WPos but sent no WCO in 40 status reports")
        return mpos

    def position(self) -> Vec3:
        with self._op_lock:
            self._ready()
            return self._to_stage(self._mpos(self.query_status()))

    # -- real-time control --------------------------------------------------------------------
    def feed_hold(self) -> None:
        """``!``: decelerate to a stop; position kept; ``resume()`` continues the move."""
        self.realtime(b"!")

    def resume(self, timeout: float = 5.0) -> None:
        """``~``: cycle start after a feed hold, once the hold is complete (GRBL ignores it during
        ``Hold:1``, the deceleration)."""
        end = time.monotonic() + timeout
        st = self.status
        while st is not None and st.state == "Hold" and st.substate == 1 and time.monotonic() < end:
            time.sleep(self.options.status_poll_s)
            st = self.query_status(despite_fault=True)
        self.realtime(b"~")

    def jog(
        self, dx: float = 0.0, dy: float = 0.0, dz: float = 0.0, feed_mm_min: float | None = None
    ) -> None:
        """Incremental jog (``$J=G91 ...``), checked against the soft limits first."""
        with self._op_lock:
            self._ready()
            current = self._to_stage(self._mpos(self.query_status()))
            target = [c + d for c, d in zip(current, (dx, dy, dz), strict=False)]
            for i, (lo, hi) in enumerate(self._limits()):
                if not lo - 1e-9 <= target[i] <= hi + 1e-9:
                    raise LimitError(
                        self.name,
                        f"jog to {AXES[i]}={target[i]:.3f} mm is outside the soft "
                        f"limits [{lo:g}, {hi:g}] mm; nothing was sent",
                    )
            words = " ".join(f"{a}{d:.3f}" for a, d in zip(AXES, (dx, dy, dz), strict=False) if d)
            self.confirmed = None
            self.command(f"$J=G91 G21 {words} F{feed_mm_min or self.options.feed_mm_min:.1f}")

    def jog_cancel(self) -> None:
        self.realtime(b"\x85")

    def soft_reset(self) -> None:
        self._send_reset()

    def _stop_now(self) -> None:
        """Feed hold, wait (bounded) for the hold to complete, then reset to flush the planner."""
        try:
            self.link.write(b"!")
        except DeviceError:
            return
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            try:
                status = self.query_status(min(0.3, self.options.status_timeout_s), despite_fault=True)
            except DeviceError:
                break  # silent or gone: nothing to wait for
            if status.state in ("Idle", "Alarm") or (status.state == "Hold" and status.substate == 0):
                break
        try:
            self._send_reset()  # after Hold:0 the reset keeps the position (no ALARM:3)
        except DeviceError:
            pass
        self.confirmed = None

    def _abort_now(self) -> None:
        """Feed hold and reset at once (homing ignores a hold; the reset ends it with ALARM:6)."""
        try:
            self.link.write(b"!")
            self._send_reset()
        except DeviceError:
            pass
        self.confirmed = None

    def stop(self) -> None:
        self._stop_now()

    def _safe(self) -> None:
        if isinstance(self._fault, GrblAlarm):
            return  # an alarm already stopped every axis; a reset now would fall in GRBL's 500 ms window
        if self.link.is_open:
            self._stop_now()

    # -- commands registered for the command layer ----------------------------------------------
    def commands(self) -> list[CommandSpec]:
        return [
            CommandSpec(
                "recover",
                "Soft reset, resynchronise, then home (or $X when the alarm kept the position and unlock "
                "is allowed)",
                lambda a: self.recover(),
                clears_alarm=True,
            ),
            CommandSpec(
                "unlock",
                "$X: leave the alarm without homing (only if allow_unlock)",
                lambda a: self.unlock(),
                clears_alarm=True,
            ),
            CommandSpec(
                "home",
                "$H homing cycle (after an alarm: reset first)",
                lambda a: self.home(),
                clears_alarm=True,
            ),
            *stage_motion_commands(
                self,
                jog="Incremental jog ($J=G91), within the soft limits",
                jog_cancel="Cancel a jog (0x85)",
                feed_hold="Feed hold (!): decelerate and hold",
                resume="Cycle start (~) once the hold is complete",
            ),
        ]

    # -- reports ------------------------------------------------------------------------------
    def pose(self) -> dict[str, Any]:
        pos = self.confirmed
        if pos is None:
            st = self.status
            mpos = st.machine_position(self.wco) if st is not None else None
            pos = self._to_stage(mpos) if mpos is not None else (math.nan, math.nan, math.nan)
        return {
            "x_mm": pos[0],
            "y_mm": pos[1],
            "z_mm": pos[2],
            "confirmed": self.confirmed is not None,
            "target_mm": list(self._target) if self._target else None,
        }

    def _clear_with(self) -> list[str]:
        """The commands that clear the current alarm or fault (the phone page shows these buttons)."""
        if self.alarm is None and self._fault is None:
            return []
        kept = self.alarm in POSITION_KEPT_ALARMS and self.homed
        ways = ["unlock"] if self.options.allow_unlock and (kept or not self.options.homing_enabled) else []
        return ways + (["home"] if self.options.homing_enabled else []) + ["recover"]

    def probe(self) -> dict[str, Any]:
        info: dict[str, Any] = {
            "device": self.name,
            "kind": self.kind,
            "port": self.options.port,
            "firmware": f"Grbl {self.version}" if self.version else None,
            "build_options": self.build_options,
        }
        try:
            status = self.query_status()
            info.update(
                state=status.state + (f":{status.substate}" if status.substate is not None else ""),
                position_mm=list(self._to_stage(self._mpos(status))),
                homed=self.homed,
                pins=status.pins,
            )
        except DeviceError as exc:
            info.update(state="unreachable", error=str(exc))
        return info

    def health(self) -> dict[str, Any]:
        st = self.status
        return {
            "ok": self._open and self._fault is None and self.link.is_open,
            "state": None if st is None else st.state,
            "homed": self.homed,
            "alarm": self.alarm,
            "alarm_text": None if self.alarm is None else ALARM_MEANINGS.get(self.alarm, "unknown alarm"),
            "clear_with": self._clear_with(),
            "moves": self.moves,
            "faults": self.faults,
            "last_recovery": self.recoveries[-1] if self.recoveries else None,
            "error": None if self._fault is None else str(self._fault),
            "reconnects": max(0, self.link.opens - 1),
        }
