"""The emulated GRBL board's line parser (a mixin of ``GrblBoard``): ``$`` system commands, ``$J=`` jogs
and G-code lines, with GRBL 1.1's error codes (``gcode.c``, ``system.c``, ``jog.c``)."""

from __future__ import annotations

import re
import time

from agent.drivers.fake_firmware.grbl_model import (
    INT_SETTINGS,
    LINE_MAX,
    PLANNER_BLOCKS,
    RX_BUFFER,
    VERSION,
    WORD,
    Block,
    GcodeError,
    stored_chars,
)


class GcodeLines:
    """Parses and executes one line; the board's state lives on ``GrblBoard``."""

    # -- lines --------------------------------------------------------------------------------
    def _execute_line(self, line: str) -> None:
        if not line:
            self.send_line("ok")
            return
        self.commands.append(line)
        if self.faults.error_next:
            code, self.faults.error_next = self.faults.error_next, 0
            self.send_line(f"error:{code}")
            return
        if stored_chars(line) >= LINE_MAX:
            self.send_line("error:11")
            return
        try:
            if line.startswith("$"):
                self._system_command(line)
            else:
                self._gcode(line)
        except GcodeError as exc:
            self.send_line(f"error:{exc.code}")

    def _system_command(self, line: str) -> None:
        cmd = line[1:].upper().replace(" ", "")
        busy = self.state in ("Run", "Jog", "Home") or self.state.startswith("Hold")
        if cmd == "":
            self.send_line("[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]")
        elif cmd == "$":
            if busy:
                raise GcodeError(8)
            for key in sorted(self.settings):
                value = self.settings[key]
                self.send_line(f"${key}={int(value)}" if key in INT_SETTINGS else f"${key}={value:.3f}")
        elif cmd == "I":
            if busy:
                raise GcodeError(8)
            self.send_line(f"[VER:{VERSION}:]")
            self.send_line(f"[OPT:V,{PLANNER_BLOCKS},{RX_BUFFER}]")
        elif cmd == "G":
            m = self.modal
            self.send_line(
                f"[GC:{m['motion']} G54 G17 {m['units']} {m['distance']} G94 M5 M9 T0 F{m['feed']:g} S0]"
            )
        elif cmd == "#":
            w = ",".join(f"{v:.3f}" for v in self.wco)
            for cs in ("G54", "G55", "G56", "G57", "G58", "G59"):
                self.send_line(f"[{cs}:{w if cs == 'G54' else '0.000,0.000,0.000'}]")
            self.send_line("[G28:0.000,0.000,0.000]")
            self.send_line("[G30:0.000,0.000,0.000]")
            self.send_line("[G92:0.000,0.000,0.000]")
            self.send_line("[TLO:0.000]")
            self.send_line("[PRB:0.000,0.000,0.000:0]")
        elif cmd == "N":
            self.send_line("$N0=")
            self.send_line("$N1=")
        elif cmd == "X":
            if self.state == "Alarm":
                self.send_line("[MSG:Caution: Unlocked]")
                self.state = "Idle"
        elif cmd == "H":
            if not self.settings[22]:
                raise GcodeError(5)
            if busy:
                raise GcodeError(8)
            self.homing_s = self._homing_duration()
            self.state = "Home"
            self.executing = True
            self.homing_started = time.monotonic()
            self.homing_until = self.homing_started + self.real(self.homing_s)
            return  # ok when the cycle ends
        elif cmd.startswith("J="):
            self._jog(line[3:])
            return
        elif re.fullmatch(r"\d+=[-+]?[\d.]+", cmd):
            key, value = cmd.split("=")
            if busy:
                raise GcodeError(8)
            if int(key) not in self.settings:
                raise GcodeError(3)
            self.settings[int(key)] = float(value)
        else:
            raise GcodeError(3)
        self.send_line("ok")

    def _words(self, text: str) -> list[tuple[str, float]]:
        text = re.sub(r"\(.*?\)", "", text.upper()).split(";")[0].replace(" ", "")
        words = []
        pos = 0
        for m in WORD.finditer(text):
            if m.start() != pos:
                raise GcodeError(1)
            words.append((m.group(1), float(m.group(2))))
            pos = m.end()
        if pos != len(text):
            raise GcodeError(2 if text[pos : pos + 1].isalpha() else 1)
        return words

    def _soft_limit_violation(self, target: tuple[float, float, float]) -> bool:
        if not self.settings[20]:
            return False
        return any(not (-self.settings[130 + i] - 1e-6 <= target[i] <= 1e-6) for i in range(3))

    def _jog(self, text: str) -> None:
        if self.state not in ("Idle", "Jog"):
            raise GcodeError(9 if self.state == "Alarm" else 8)
        words = self._words(text)
        letters = [w for w, _ in words]
        if "F" not in letters:
            raise GcodeError(22)
        distance = self.modal["distance"]
        machine = False
        target = list(self.current_position() if not self.planner else self.planner[-1].target)
        feed = 0.0
        axes = {}
        for letter, value in words:
            if letter == "G":
                if value == 91:
                    distance = "G91"
                elif value == 90:
                    distance = "G90"
                elif value == 53:
                    machine = True
                elif value in (20, 21):
                    pass
                else:
                    raise GcodeError(16)
            elif letter == "F":
                feed = value
            elif letter in "XYZ":
                axes["XYZ".index(letter)] = value
            else:
                raise GcodeError(16)
        if not axes:
            raise GcodeError(26)
        for i, v in axes.items():
            if distance == "G91":
                target[i] += v
            else:
                target[i] = v if machine else v + self.wco[i]
        if self._soft_limit_violation(tuple(target)):
            raise GcodeError(15)
        self.planner.append(Block(tuple(target), feed, jog=True))
        self.send_line("ok")

    def _gcode(self, line: str) -> None:
        """A G-code line, in gcode.c's order: words, modal groups, then dwell or motion."""
        words = self._words(line)
        if self.state == "Alarm":
            raise GcodeError(9)
        if self.state == "Jog":
            raise GcodeError(8)
        gcodes, axes, feed, p_value, line_no = self._gcode_words(words)
        motion, machine_coords, dwell = self._modal_groups(gcodes)
        if feed is not None:
            self.modal["feed"] = feed
        if dwell:
            self._dwell(p_value, axes)
            return  # ok once the planner has drained and the dwell has passed
        self.modal["motion"] = motion
        if axes and not self._linear_move(motion, axes, machine_coords, line_no):
            return  # a soft-limit alarm: this line's ok comes later
        self.send_line("ok")

    @staticmethod
    def _gcode_words(
        words: list[tuple[str, float]],
    ) -> tuple[list[float], dict[int, float], float | None, float | None, int | None]:
        """Sort a line's words (gcode.c step 1): G codes, axis words, F, P, N; repeats are error 25."""
        seen = set()
        gcodes = []
        axes: dict[int, float] = {}
        feed = None
        p_value = None
        line_no = None
        for letter, value in words:
            if letter != "G" and letter != "M":
                if letter in seen:
                    raise GcodeError(25)
                seen.add(letter)
            if letter == "G":
                gcodes.append(value)
            elif letter == "M":
                if value not in (0, 1, 2, 3, 4, 5, 8, 9, 30):
                    raise GcodeError(20)
            elif letter in "XYZ":
                axes["XYZ".index(letter)] = value
            elif letter == "F":
                if value < 0:
                    raise GcodeError(4)
                feed = value
            elif letter == "P":
                p_value = value
            elif letter == "N":
                line_no = int(value)
            elif letter in "ST":
                pass
            else:
                raise GcodeError(20)
        return gcodes, axes, feed, p_value, line_no

    def _modal_groups(self, gcodes: list[float]) -> tuple[str, bool, bool]:
        """The line's G codes by modal group (two of one group are error 21); sets distance and units."""
        motion = self.modal["motion"]
        machine_coords = False
        dwell = False
        groups: dict[str, float] = {}
        for g in gcodes:
            if g in (0, 1):
                group = "motion"
                motion = f"G{int(g)}"
            elif g in (90, 91):
                group = "distance"
                self.modal["distance"] = f"G{int(g)}"
            elif g in (20, 21):
                group = "units"
                self.modal["units"] = f"G{int(g)}"
            elif g == 53:
                group = "nonmodal"
                machine_coords = True
            elif g == 4:
                group = "nonmodal"
                dwell = True
            elif g in (17, 54, 94):
                group = f"g{g}"
            else:
                raise GcodeError(20)
            if group in groups:
                raise GcodeError(21)
            groups[group] = g
        return motion, machine_coords, dwell

    def _dwell(self, p_value: float | None, axes: dict[int, float]) -> None:
        if p_value is None:
            raise GcodeError(28)
        if axes:
            raise GcodeError(31)
        self.dwell_until = self.now() + p_value
        self.executing = True  # mc_dwell() -> protocol_buffer_synchronize(): the ok is owed

    def _linear_move(
        self, motion: str, axes: dict[int, float], machine_coords: bool, line_no: int | None
    ) -> bool:
        """Plan a G0/G1 block; False when its target breaks the soft limits (alarm 2, ok owed)."""
        if machine_coords and self.modal["distance"] == "G91":
            raise GcodeError(30)
        base = list(
            self.planner[-1].target
            if self.planner
            else (self.block.target if self.block else self.current_position())
        )
        scale = 25.4 if self.modal["units"] == "G20" else 1.0
        target = list(base)
        for i, v in axes.items():
            v *= scale
            if self.modal["distance"] == "G91" and not machine_coords:
                target[i] = base[i] + v
            else:
                target[i] = v if machine_coords else v + self.wco[i]
        if motion == "G1" and not self.modal["feed"]:
            raise GcodeError(22)
        rate = (
            self.modal["feed"] * scale
            if motion == "G1"
            else max(self.settings[110], self.settings[111], self.settings[112])
        )
        if self._soft_limit_violation(tuple(target)):
            if self.state == "Run":  # GRBL holds the machine first, then resets into the alarm
                self.mpos = self.current_position()
            self.executing = True  # mc_line() returns into the parser: this line's ok comes later
            self._alarm(2)
            return False
        self.planner.append(Block(tuple(target), rate, line_no=line_no))
        if self.state == "Idle":
            self.state = "Run"
        return True
