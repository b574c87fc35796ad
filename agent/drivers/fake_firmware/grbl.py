"""A GRBL 1.1 emulator: the serial interface of a 3-axis GRBL board, with motion that takes time.

What it models (from GRBL 1.1's interface documentation): the 128-byte serial receive buffer that lines
wait in until the 15-block planner has room; ``ok``/``error:N`` per line; the real-time bytes (``?``
status, ``!`` feed hold, ``~`` cycle start, 0x18 soft reset, 0x85 jog cancel, overrides); the boot banner;
the power-up alarm lock when homing is enabled; ``$$``/``$N=v`` settings kept in "EEPROM" across resets
and replugs; ``$I``, ``$G``, ``$#``, ``$N``, ``$X``, ``$H`` (no status reports while homing); jogging
(``$J=``); ``G4 P0`` answered only when the planner has drained; soft limits in machine space
``[-max_travel, 0]`` (homing to the positive end, GRBL's default); ``ALARM:N`` with the limit alarms
waiting for a reset; a reset during motion raising ``ALARM:3`` (position lost).

Motion: each block is a trapezoidal move from rest to rest (no junction blending); feed hold decelerates
at the axis acceleration and resumes from rest.

Firmware timing and quirks modelled, each from the gnea/grbl 1.1h source (read, not copied):

- **500 ms alarm report delay** (``report.c`` ``report_alarm_message()``: ``delay_ms(500)`` after printing
  ``ALARM:N``). The main loop is blocked meanwhile; the serial interrupt still takes bytes, so a ``?`` or a
  0x18 only sets a flag. Knob ``alarm_delay_s`` (real seconds, not scaled; default 0.5).
- **Reset lost inside that window after a limit alarm** (``protocol.c`` ``protocol_exec_rt_system()``:
  for ``EXEC_ALARM_HARD_LIMIT``/``EXEC_ALARM_SOFT_LIMIT`` it prints ``[MSG:Reset to continue]``, calls
  ``system_clear_exec_state_flag(EXEC_RESET)`` and spins until a *new* reset). Only ALARM:1 and 2 lock
  like this; the other alarms leave the board in Alarm state, and the ones raised by a reset (3, 6) or
  with one (9: ``limits.c`` ``limits_go_home()`` calls ``mc_reset()``) reboot after the delay.
- **No status while homing or locked** (``limits.c`` ``limits_go_home()`` and the lock loop above never
  call the status report): a ``?`` only sets ``EXEC_STATUS_REPORT`` and is answered when the main loop runs
  again (after homing, after the report delay). A reset clears it unanswered (``main.c`` zeroes
  ``sys_rt_exec_state`` on every re-initialisation).
- **``ok`` for the aborted line** (``protocol.c`` ``protocol_main_loop()`` prints the status of the line
  it was executing, ``report_status_message(gc_execute_line(line))``, before it sees ``sys.abort`` and
  returns): a line blocked in ``G4`` (``mc_dwell()`` -> ``protocol_buffer_synchronize()``), in ``$H`` or
  waiting for planner room (``mc_line()``), or the line that raised ALARM:2, gets ``ok`` after the reset
  and before the banner.
- **``[MSG:Check Limits]``** after a reset with a limit switch pressed (``protocol.c``
  ``protocol_main_loop()``, ``CHECK_LIMITS_AT_INIT`` with hard limits on); knob ``check_limits`` (default 1).
- **Hard limits** (``$21``; ``limits.c`` ``ISR(LIMIT_INT_vect)``): one switch per axis at the homing end
  (machine 0 when homing to +, ``$23`` bit set: at -max_travel), tripping on the edge into the switch
  during motion: ALARM:1, the steppers stop where they are (position lost).
- **Homing** (``limits.c`` ``limits_go_home()``, ``config.h`` ``HOMING_CYCLE_0`` Z then ``HOMING_CYCLE_1``
  X and Y): per cycle, seek to the switch at ``$25`` capped by each axis' ``$110``-``$112``, pull off
  ``$27``, locate at ``$24``, pull off again. Machine position afterwards: ``-$27`` on each axis.
- **WCO/Ov only in some reports** (``report.c`` ``report_realtime_status()``: ``report_wco_counter``
  refreshes every 10 reports idle / 30 busy, ``report_ovr_counter`` every 10 / 20, and a WCO report
  forces Ov into the next one; both counters start at 0 after a reset). **Pn only while a pin is active**.
- **80-character line limit counting stored characters** (``protocol.c`` ``protocol_main_loop()``: spaces,
  control characters, ``(...)`` and ``;`` comments are not stored; ``char_counter >= LINE_BUFFER_SIZE-1``
  is an overflow, error:11).
- **No DTR reset on a pty** (``pty.PtyBridge``): the board boots once when the bridge starts; opening the
  tty does not reboot it, so a driver sees no banner unless it sends 0x18.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque

from agent.drivers.fake_firmware.base import Board, SimPort
from agent.drivers.fake_firmware.grbl_gcode import GcodeLines
from agent.drivers.fake_firmware.grbl_model import (  # noqa: F401  (re-exported)
    ALARM_REPORT_DELAY_S,
    BANNER,
    DEFAULT_SETTINGS,
    HOMING_CYCLES,
    LOCKING_ALARMS,
    OVR_REFRESH,
    PLANNER_BLOCKS,
    RX_BUFFER,
    SWITCH_EPS_MM,
    TICK_S,
    WCO_REFRESH,
    Block,
    GcodeError,
    Segment,
    stored_chars,
)


class GrblBoard(GcodeLines, Board):
    line_end = b"\r\n"

    def __init__(self, name: str, params: dict[str, str]):
        super().__init__(name, params)
        self.settings = dict(DEFAULT_SETTINGS)
        for key, value in params.items():  # s130=500 overrides $130 (the board's EEPROM at delivery)
            if key.startswith("s") and key[1:].isdigit() and int(key[1:]) in self.settings:
                self.settings[int(key[1:])] = float(value)
        self.wco = [float(v) for v in params.get("wco", "0,0,0").split(",")]  # G54 offset in "EEPROM"
        self.overflows = 0  # bytes the host sent into a full receive buffer (a driver bug)
        self.max_rx_used = 0
        self.reports = 0
        self.alarms: list[int] = []
        self.commands: list[str] = []
        self.alarm_delay_s = float(params.get("alarm_delay_s", ALARM_REPORT_DELAY_S))
        self.check_limits = params.get("check_limits", "1") not in ("0", "false", "no")
        self.lost_resets = 0  # 0x18 bytes that arrived inside the alarm report delay and were discarded
        self.homing_s: float | None = None  # duration of the last homing cycle (board seconds)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"grbl-{name}", daemon=True)
        self._power_up()
        self._thread.start()

    # -- state --------------------------------------------------------------------------------
    def _power_up(self) -> None:
        """Power-up or DTR reboot: GRBL counts from MPos 0 wherever the axes physically stand."""
        old = getattr(self, "offset", None)
        if old is None:  # first power-up: the carriage stands mid-travel (param power_up_mpos=x,y,z)
            given = self.params.get("power_up_mpos")
            travel = [self.settings[130 + i] for i in range(3)]
            old = [float(v) for v in given.split(",")] if given else [-t / 2 for t in travel]
            self.mpos = [0.0, 0.0, 0.0]
        physical = [m + o for m, o in zip(self.mpos, old, strict=False)]
        self.offset = physical  # true machine position = reported MPos + offset (0 once homed)
        self.mpos = [0.0, 0.0, 0.0]
        self.homed = False
        self._reset_runtime()
        self.state = "Alarm" if self.settings[22] else "Idle"
        self._schedule_boot()

    def _reset_runtime(self) -> None:
        self.rx = bytearray()
        self.planner: deque[Block] = deque()
        self.segment: Segment | None = None
        self.block: Block | None = None
        self.hold = False
        self.hold_segment: Segment | None = None
        self.dwell_until: float | None = None
        self.homing_until: float | None = None
        self.homing_started: float | None = None
        self.locked = False  # ALARM:1/2 wait for a new reset: nothing but a reset is processed
        self.report_delay_until: float | None = None  # report_alarm_message()'s 500 ms
        self.reported_alarm: int | None = None
        self.reset_requested = False  # EXEC_RESET set while the main loop is blocked
        self.status_requested = False  # EXEC_STATUS_REPORT set while the main loop is blocked
        self.executing = False  # a line is being executed: its ok is still owed, even across a reset
        self.wco_counter = 0
        self.ovr_counter = 0
        self.pins = ""  # pins forced by a fault knob (the limit switches come from the position)
        self.switch_pressed = self._pressed()
        self.modal = {"motion": "G0", "distance": "G90", "units": "G21", "feed": 0.0}
        self.move_started = False
        self.fault_fired = False
        self.jog_active = False
        self.ov = [100, 100, 100]

    def _schedule_boot(self) -> None:
        self.boot_at = time.monotonic() + self.faults.late_banner_s
        self.booted = False

    def power_off(self) -> None:
        self.segment = None
        self.planner.clear()

    def shutdown(self) -> None:
        self._stop.set()

    def on_open(self) -> None:
        # the Arduino's auto-reset on DTR: opening the port reboots GRBL (settings survive)
        self._power_up()

    def replug(self) -> None:
        with self.lock:
            super().replug()
            self._power_up()

    def unplug(self) -> None:
        super().unplug()

    # -- limit switches -----------------------------------------------------------------------
    def _switch_mpos(self, axis: int) -> float:
        """Machine position of the axis' switch: the homing end (``$23`` bit set: the negative end)."""
        return -self.settings[130 + axis] if int(self.settings[23]) >> axis & 1 else 0.0

    def _pressed(self, pos: list[float] | None = None) -> str:
        """Axes whose switch is closed at reported position ``pos`` (the true position decides)."""
        pos = self.mpos if pos is None else pos
        out = ""
        for i, axis in enumerate("XYZ"):
            switch = self._switch_mpos(i)
            towards = -1.0 if int(self.settings[23]) >> i & 1 else 1.0
            if (pos[i] + self.offset[i] - switch) * towards >= -SWITCH_EPS_MM:
                out += axis
        return out

    def _main_loop_blocked(self) -> bool:
        return self.homing_until is not None or self.report_delay_until is not None or self.locked

    # -- input --------------------------------------------------------------------------------
    def receive(self, data: bytes) -> None:
        with self.lock:
            self.rx_log.append(data)
            if not self.booted:
                return  # the bootloader ignores input until GRBL starts
            for byte in data:
                self._receive_byte(byte)

    def _receive_byte(self, byte: int) -> None:
        if byte == 0x3F:  # '?'
            if self._main_loop_blocked():  # only the flag is set; answered when the loop runs again
                self.status_requested = True
            else:
                self._status_report()
        elif byte == 0x21:  # '!'
            self._feed_hold()
        elif byte == 0x7E:  # '~'
            self._cycle_start()
        elif byte == 0x18:
            if self.report_delay_until is not None:
                self.reset_requested = True  # a limit alarm discards it when the delay ends
            else:
                self._soft_reset()
        elif byte == 0x85:
            self._jog_cancel()
        elif 0x80 <= byte <= 0xA4:
            self._override(byte)
        else:
            if len(self.rx) >= RX_BUFFER - 1:
                self.overflows += 1
                return
            self.rx.append(byte)
            self.max_rx_used = max(self.max_rx_used, len(self.rx))

    def _override(self, byte: int) -> None:
        if byte == 0x90:
            self.ov[0] = 100
        elif byte in (0x91, 0x92, 0x93, 0x94):
            step = {0x91: 10, 0x92: -10, 0x93: 1, 0x94: -1}[byte]
            self.ov[0] = max(10, min(200, self.ov[0] + step))
        elif byte in (0x95, 0x96, 0x97):
            self.ov[1] = {0x95: 100, 0x96: 50, 0x97: 25}[byte]

    # -- real-time commands -------------------------------------------------------------------
    def _feed_hold(self) -> None:
        if self.state in ("Alarm", "Home", "Sleep") or self.state.startswith("Door"):
            return
        if self.state == "Jog":
            self._begin_hold(jog_cancel=True)
            return
        if self.state == "Run":
            self._begin_hold()
        elif self.state == "Idle":
            self.hold = True
            self.state = "Hold:0"

    def _begin_hold(self, jog_cancel: bool = False) -> None:
        t = self.now()
        seg = self.segment
        if seg is None:
            self.state = "Hold:0"
            self.hold = True
            return
        s, v = seg.state_at(t)
        pos = seg.position(t)
        stop_len = min(seg.length - s, v * v / (2 * seg.accel)) if seg.accel > 0 else 0.0
        stop_target = tuple(p + u * stop_len for p, u in zip(pos, seg.unit, strict=False))
        self.hold_segment = Segment(pos, stop_target, v, seg.accel, t, v0=v)
        self.segment = None
        self.hold = True
        if jog_cancel:
            self.jog_active = False
            self.planner = deque(b for b in self.planner if not b.jog)
            self.block = None
            self.state = "Jog"  # decelerate, then Idle
        else:
            self.state = "Hold:1"

    def _cycle_start(self) -> None:
        if self.state == "Hold:0":
            self.hold = False
            self.state = "Run" if (self.block or self.planner) else "Idle"
            if self.block is not None:
                self.segment = self._segment_for(self.block)

    def _jog_cancel(self) -> None:
        if self.state == "Jog":
            self._begin_hold(jog_cancel=True)

    def _soft_reset(self) -> None:
        """0x18 taken by the main loop (motion_control.c ``mc_reset()``)."""
        if self.locked:
            self._reboot()
            return
        in_motion = self.state in ("Run", "Jog", "Hold:1", "Home")
        if in_motion:
            if self.segment is not None:
                self.mpos = self.segment.position(self.now())
            elif self.hold_segment is not None:
                self.mpos = self.hold_segment.position(self.now())
            self.homed = False
            self.reset_requested = True  # the reboot follows the alarm report
            self._alarm(6 if self.state == "Home" else 3)
            return
        self._reboot()

    def _reboot(self) -> None:
        """The abort returns to main(): the owed ok, then re-initialisation and the banner."""
        if self.executing or (len(self.planner) >= PLANNER_BLOCKS and b"\n" in self.rx):
            self.send_line("ok")  # protocol_main_loop() reports the interrupted line before returning
        was_alarm = self.state == "Alarm"
        self._reset_runtime()
        self.state = "Alarm" if was_alarm else "Idle"
        self._schedule_boot()
        if not self.faults.late_banner_s:
            self._boot()

    def _boot(self) -> None:
        self.booted = True
        self.send_raw(b"\r\n")
        self.send_line(BANNER)
        self.switch_pressed = self._pressed()
        if self.settings[21] and self.check_limits and self.switch_pressed:
            self.state = "Alarm"  # CHECK_LIMITS_AT_INIT
            self.send_line("[MSG:Check Limits]")
        if self.state == "Alarm":
            self.send_line("[MSG:'$H'|'$X' to unlock]")

    def _alarm(self, code: int) -> None:
        """``ALARM:N``, then the main loop is blocked for the report delay (see ``_end_report_delay``)."""
        self.alarms.append(code)
        blocked_line = len(self.planner) >= PLANNER_BLOCKS and b"\n" in self.rx
        self.executing = self.executing or blocked_line or self.dwell_until is not None
        self.state = "Alarm"
        self.segment = None
        self.hold_segment = None
        self.planner.clear()
        self.block = None
        self.homing_until = None
        self.dwell_until = None
        self.send_line(f"ALARM:{code}")
        self.reported_alarm = code
        self.report_delay_until = time.monotonic() + self.alarm_delay_s

    def _end_report_delay(self) -> None:
        self.report_delay_until = None
        if self.reported_alarm in LOCKING_ALARMS:
            if self.reset_requested:
                self.lost_resets += 1
            self.reset_requested = False  # system_clear_exec_state_flag(EXEC_RESET)
            self.send_line("[MSG:Reset to continue]")
            self.locked = True
        elif self.reset_requested:
            self._reboot()
        elif self.status_requested:
            self.status_requested = False
            self._status_report()

    # -- status -------------------------------------------------------------------------------
    def current_position(self) -> list[float]:
        t = self.now()
        if self.segment is not None:
            return self.segment.position(t)
        if self.hold_segment is not None:
            return self.hold_segment.position(t)
        return list(self.mpos)

    def _speed(self) -> float:
        t = self.now()
        seg = self.segment or self.hold_segment
        if seg is None:
            return 0.0
        return seg.state_at(t)[1] * 60.0

    def _status_report(self) -> None:
        self.reports += 1
        pos = self.current_position()
        mask = int(self.settings[10])
        fields = [self.state]
        if mask & 1:
            fields.append("MPos:" + ",".join(f"{p:.3f}" for p in pos))
        else:
            fields.append("WPos:" + ",".join(f"{p - w:.3f}" for p, w in zip(pos, self.wco, strict=False)))
        if mask & 2:
            fields.append(f"Bf:{PLANNER_BLOCKS - len(self.planner)},{RX_BUFFER - 1 - len(self.rx)}")
        if self.block is not None and self.block.line_no is not None:
            fields.append(f"Ln:{self.block.line_no}")
        fields.append(f"FS:{self._speed():.0f},0")
        pins = "".join(a for a in "XYZ" if a in self._pressed(pos) + self.pins)
        if pins:  # report.c: the Pn field is left out while no pin is active
            fields.append(f"Pn:{pins}")
        busy = self.state in ("Run", "Jog", "Home") or self.state.startswith(("Hold", "Door"))
        if self.wco_counter > 0:
            self.wco_counter -= 1
        else:
            self.wco_counter = WCO_REFRESH[busy] - 1
            if self.ovr_counter == 0:
                self.ovr_counter = 1  # a WCO report puts Ov into the next one
            fields.append("WCO:" + ",".join(f"{w:.3f}" for w in self.wco))
        if self.ovr_counter > 0:
            self.ovr_counter -= 1
        else:
            self.ovr_counter = OVR_REFRESH[busy] - 1
            fields.append("Ov:" + ",".join(str(o) for o in self.ov))
        self.send_line("<" + "|".join(fields) + ">")

    # -- the main loop ------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.wait(TICK_S):
            try:
                with self.lock:
                    if self.unplugged:
                        continue
                    if not self.booted:
                        if self.port is not None and time.monotonic() >= self.boot_at:
                            self._boot()
                        continue
                    self._tick()
            except Exception as exc:  # an emulator bug must not pass silently
                self.send_line(f"[MSG:emulator crashed: {exc}]")
                raise

    def _tick(self) -> None:
        if self.report_delay_until is not None:
            if time.monotonic() >= self.report_delay_until:
                self._end_report_delay()
            return
        if self.locked:
            return
        t = self.now()
        moving = self.segment is not None or self.hold_segment is not None
        self._advance_motion(t)
        if self._hard_limit_tripped(moving):
            return
        if self.homing_until is not None:
            self._homing_tick()
            return
        if self.dwell_until is not None:
            if self.segment or self.block or self.planner or self.hold or self.hold_segment:
                return
            if self.state == "Run":
                self.state = "Idle"
            if t >= self.dwell_until:
                self.dwell_until = None
                self.executing = False
                self.send_line("ok")
            return
        while True:
            idx = self.rx.find(b"\n")
            if idx < 0:
                return
            if len(self.planner) >= PLANNER_BLOCKS:
                return
            raw = bytes(self.rx[:idx])
            del self.rx[: idx + 1]
            self._execute_line(raw.decode("ascii", "replace").strip())
            if self._main_loop_blocked() or self.dwell_until is not None:
                return

    def _hard_limit_tripped(self, moving: bool) -> bool:
        """limits.c ISR(LIMIT_INT_vect): a switch closing during motion kills the steppers (ALARM:1)."""
        pressed = self._pressed(self.current_position())
        new = [a for a in pressed if a not in self.switch_pressed]
        self.switch_pressed = pressed
        if not new or not self.settings[21] or not moving:
            return False
        self.mpos = self.current_position()
        self.homed = False
        self._alarm(1)
        return True

    def _homing_duration(self) -> float:
        """Board seconds of ``$H`` from the true position: Z, then X and Y (limits.c, config.h)."""
        pulloff, locate = self.settings[27], max(self.settings[24], 1e-3) / 60.0
        total = 0.0
        for cycle in HOMING_CYCLES:
            seek = 0.0
            for i in cycle:
                rate = min(self.settings[25], self.settings[110 + i]) / 60.0
                distance = abs(self._switch_mpos(i) - self.mpos[i] - self.offset[i])
                seek = max(seek, distance / rate + 2 * pulloff / rate)
            total += seek + pulloff / locate
        return total

    def _homing_tick(self) -> None:
        f = self.faults
        if f.alarm_mid_move and self.homing_started is not None:
            if time.monotonic() >= (self.homing_started + self.homing_until) / 2:
                code, f.alarm_mid_move = f.alarm_mid_move, 0
                self.homed = False
                self.reset_requested = True  # limits_go_home() calls mc_reset() on a homing failure
                self._alarm(code)
                return
        if time.monotonic() >= self.homing_until:
            self.homing_until = None
            pulloff = self.settings[27]
            self.mpos = [
                self._switch_mpos(i) + (pulloff if int(self.settings[23]) >> i & 1 else -pulloff)
                for i in range(3)
            ]
            self.offset = [0.0, 0.0, 0.0]
            self.switch_pressed = self._pressed()
            self.homed = True
            self.state = "Idle"
            self.executing = False
            self.send_line("ok")
            if self.status_requested:  # the '?' that came during the cycle
                self.status_requested = False
                self._status_report()

    def _advance_motion(self, t: float) -> None:
        if self.hold_segment is not None:
            if self.hold_segment.done(t):
                self.mpos = list(self.hold_segment.target)
                self.hold_segment = None
                if self.state == "Jog":  # a cancelled jog ends in Idle with the jog blocks flushed
                    self.hold = False
                    self.state = "Idle"
                else:
                    self.state = "Hold:0"
            return
        if self.hold:
            return
        seg = self.segment
        if seg is not None:
            frac = min(1.0, (t - seg.t0) / seg.duration) if seg.duration > 0 else 1.0
            if frac >= 0.5 and not self.fault_fired and not self.block.jog:
                if self._mid_move_faults(seg, t):
                    return
            if seg.done(t):
                self.mpos = list(seg.target)
                self.segment = None
                self.block = None
        if self.segment is None and self.planner:
            self.block = self.planner.popleft()
            self.segment = self._segment_for(self.block)
            self.fault_fired = False
            self.state = "Jog" if self.block.jog else "Run"
        if self.segment is None and self.block is None and self.state in ("Run", "Jog"):
            self.state = "Idle"

    def _mid_move_faults(self, seg: Segment, t: float) -> bool:
        f = self.faults
        if f.error_mid_move and self.dwell_until is not None:
            # the line waiting behind the motion (the driver's G4 P0) fails; motion goes on
            code, f.error_mid_move = f.error_mid_move, 0
            self.fault_fired = True
            self.dwell_until = None
            self.send_line(f"error:{code}")
            return False
        if f.alarm_mid_move:
            code, f.alarm_mid_move = f.alarm_mid_move, 0
            self.fault_fired = True
            self.mpos = seg.position(t)  # the steppers are killed where they are
            self.homed = False
            self.pins = "X" if code == 1 else ""  # a switch bounce: released again after the reset
            self._alarm(code)
            return True
        if f.disconnect_mid_move:
            f.disconnect_mid_move = False
            self.fault_fired = True
            self.mpos = seg.position(t)
            self.segment = None
            self.unplug()  # under the board lock (re-entrant): no reply can slip out in between
            return True
        if f.hang_mid_move:
            f.hang_mid_move = False
            self.fault_fired = True
            f.silent = True
        return False

    def _segment_for(self, block: Block) -> Segment:
        start = self.current_position()
        delta = [b - a for a, b in zip(start, block.target, strict=False)]
        length = math.sqrt(sum(d * d for d in delta)) or 1.0
        feed = block.feed_mm_min * (self.ov[0] / 100.0 if not block.jog else 1.0)
        vmax = feed / 60.0
        accel = float("inf")
        for i, d in enumerate(delta):
            if abs(d) > 1e-9:  # no axis may exceed its own rate or acceleration
                vmax = min(vmax, self.settings[110 + i] / 60.0 * length / abs(d))
                accel = min(accel, self.settings[120 + i] * length / abs(d))
        if accel == float("inf"):
            accel = 1.0
        return Segment(start, block.target, vmax, accel, self.now())


class Serial(SimPort):
    """``grblsim://<name>?time_scale=0.01&late_banner_s=0.5&s130=600`` opens the emulated GRBL ``name``."""

    scheme = "grblsim"
    board_class = GrblBoard
