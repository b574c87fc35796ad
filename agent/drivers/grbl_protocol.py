"""GRBL 1.1's side of the wire: buffer sizes, error and alarm codes (from GRBL's own CSV tables), the
typed errors they become, and the parsers of status reports and push messages. No I/O here
(``grbl_stream`` sends and reads, ``grbl`` is the driver)."""

from __future__ import annotations

import re
import time
from dataclasses import dataclass, field

from agent.errors import (
    DeviceRejected,
    LimitError,
    MotionFault,
)

RX_BUFFER_BYTES = 128  # GRBL's serial receive buffer (character counting keeps below it)
LINE_BUFFER_BYTES = 80  # GRBL's line buffer: longer lines are refused with error:11
AXES = "XYZ"

# GRBL 1.1 doc/csv/error_codes_en_US.csv (code -> description)
ERROR_MEANINGS: dict[int, str] = {
    1: "G-code words consist of a letter and a value. Letter was not found.",
    2: "Missing the expected G-code word value or numeric value format is not valid.",
    3: "Grbl '$' system command was not recognized or supported.",
    4: "Negative value received for an expected positive value.",
    5: "Homing cycle failure. Homing is not enabled via settings.",
    6: "Minimum step pulse time must be greater than 3usec.",
    7: "An EEPROM read failed. Auto-restoring affected EEPROM to default values.",
    8: "Grbl '$' command cannot be used unless Grbl is IDLE. Ensures smooth operation during a job.",
    9: "G-code commands are locked out during alarm or jog state.",
    10: "Soft limits cannot be enabled without homing also enabled.",
    11: "Max characters per line exceeded. Received command line was not executed.",
    12: "Grbl '$' setting value cause the step rate to exceed the maximum supported.",
    13: "Safety door detected as opened and door state initiated.",
    14: "Build info or startup line exceeded EEPROM line length limit. Line not stored.",
    15: "Jog target exceeds machine travel. Jog command has been ignored.",
    16: "Jog command has no '=' or contains prohibited g-code.",
    17: "Laser mode requires PWM output.",
    20: "Unsupported or invalid g-code command found in block.",
    21: "More than one g-code command from same modal group found in block.",
    22: "Feed rate has not yet been set or is undefined.",
    23: "G-code command in block requires an integer value.",
    24: "More than one g-code command that requires axis words found in block.",
    25: "Repeated g-code word found in block.",
    26: "No axis words found in block for g-code command or current modal state which requires them.",
    27: "Line number value is invalid.",
    28: "G-code command is missing a required value word.",
    29: "G59.x work coordinate systems are not supported.",
    30: "G53 only allowed with G0 and G1 motion modes.",
    31: "Axis words found in block when no command or current modal state uses them.",
    32: "G2 and G3 arcs require at least one in-plane axis word.",
    33: "Motion command target is invalid.",
    34: "Arc radius value is invalid.",
    35: "G2 and G3 arcs require at least one in-plane offset word.",
    36: "Unused value words found in block.",
    37: "G43.1 dynamic tool length offset is not assigned to configured tool length axis.",
    38: "Tool number greater than max supported value.",
}

# GRBL 1.1 doc/csv/alarm_codes_en_US.csv
ALARM_MEANINGS: dict[int, str] = {
    1: "Hard limit triggered. Machine position is likely lost due to sudden halt. Re-homing is highly "
    "recommended.",
    2: "Soft limit alarm. G-code motion target exceeds machine travel. Machine position retained. Alarm may "
    "be safely unlocked.",
    3: "Reset while in motion. Machine position is likely lost due to sudden halt. Re-homing is highly "
    "recommended.",
    4: "Probe fail. Probe is not in the expected initial state before starting probe cycle.",
    5: "Probe fail. Probe did not contact the workpiece within the programmed travel.",
    6: "Homing fail. The active homing cycle was reset.",
    7: "Homing fail. Safety door was opened during homing cycle.",
    8: "Homing fail. Pull off travel failed to clear limit switch.",
    9: "Homing fail. Could not find limit switch within search distances.",
}
POSITION_KEPT_ALARMS = {2, 4, 5}  # the others need homing again
LOCKING_ALARMS = {1, 2}  # GRBL waits for a reset after these (and ignores one in the first 500 ms)
HOMING_CYCLES = ((2,), (0, 1))  # GRBL's default HOMING_CYCLE_0 = Z, HOMING_CYCLE_1 = X and Y
RESET_RETRY_S = 0.8  # a reset with no banner this long after it was lost: send it again


class GrblError(DeviceRejected):
    """GRBL answered ``error:N``; ``code`` is N and the message carries GRBL's meaning."""


class GrblJogLimit(GrblError, LimitError):
    """``error:15``: a jog target beyond machine travel."""


class GrblAlarm(MotionFault):
    """GRBL raised ``ALARM:N``; ``code`` is N."""


class GrblSoftLimitAlarm(GrblAlarm, LimitError):
    """``ALARM:2``: a motion target beyond GRBL's own soft limits (position is retained)."""


def grbl_error(device: str, code: int, line: str) -> GrblError:
    meaning = ERROR_MEANINGS.get(code, "unknown error code")
    cls = GrblJogLimit if code == 15 else GrblError
    return cls(device, f"GRBL error:{code} for {line!r}: {meaning}", code=code)


def grbl_alarm(device: str, code: int) -> GrblAlarm:
    meaning = ALARM_MEANINGS.get(code, "unknown alarm code")
    cls = GrblSoftLimitAlarm if code == 2 else GrblAlarm
    return cls(device, f"GRBL ALARM:{code}: {meaning}", code=code)


# -- parsing ----------------------------------------------------------------------------------
@dataclass
class GrblStatus:
    """One ``<...>`` real-time status report (GRBL 1.1 fields)."""

    state: str  # Idle, Run, Hold, Jog, Alarm, Door, Check, Home, Sleep
    substate: int | None = None  # Hold:0/1, Door:0-3
    mpos: tuple[float, ...] | None = None
    wpos: tuple[float, ...] | None = None
    wco: tuple[float, ...] | None = None
    feed: float | None = None
    spindle: float | None = None
    planner_free: int | None = None  # Bf: planner blocks available
    rx_free: int | None = None  # Bf: serial receive buffer bytes available
    line: int | None = None  # Ln
    pins: str = ""  # Pn: X Y Z P D H R S
    overrides: tuple[int, ...] | None = None  # Ov: feed, rapid, spindle %
    accessories: str | None = None  # A: S C F M
    received: float = field(default_factory=time.monotonic)
    seq: int = 0

    def machine_position(self, wco: tuple[float, ...] | None) -> tuple[float, ...] | None:
        if self.mpos is not None:
            return self.mpos
        if self.wpos is not None and wco is not None:
            return tuple(w + o for w, o in zip(self.wpos, wco, strict=False))
        return None


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split(","))


def parse_status(text: str, axes: int = 3) -> GrblStatus:
    """Parse ``<Idle|MPos:1.000,2.000,3.000|FS:0,0|...>``. Raises ``ValueError`` on anything malformed.

    Positions must have ``axes`` values (GRBL's N_AXIS): a report that lost bytes in transit usually
    still looks like numbers, but not like the right number of them.
    """

    def vector(value: str) -> tuple[float, ...]:
        out = _floats(value)
        if len(out) != axes:
            raise ValueError(f"{len(out)} coordinates in {value!r}, expected {axes}")
        return out

    if not (text.startswith("<") and text.endswith(">")):
        raise ValueError("status report not in <>")
    fields_ = text[1:-1].split("|")
    state, _, sub = fields_[0].partition(":")
    if state not in ("Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check", "Home", "Sleep"):
        raise ValueError(f"unknown machine state {fields_[0]!r}")
    status = GrblStatus(state=state, substate=int(sub) if sub else None)
    for item in fields_[1:]:
        key, sep, value = item.partition(":")
        if not sep:
            raise ValueError(f"status field {item!r} has no ':'")
        if key == "MPos":
            status.mpos = vector(value)
        elif key == "WPos":
            status.wpos = vector(value)
        elif key == "WCO":
            status.wco = vector(value)
        elif key == "FS":
            status.feed, status.spindle = _floats(value)
        elif key == "F":
            status.feed = float(value)
        elif key == "Bf":
            status.planner_free, status.rx_free = (int(v) for v in value.split(","))
        elif key == "Ln":
            status.line = int(value)
        elif key == "Pn":
            if not set(value) <= set("XYZPDHRSABC"):
                raise ValueError(f"unknown pins {value!r}")
            status.pins = value
        elif key == "Ov":
            status.overrides = tuple(int(v) for v in value.split(","))
        elif key == "A":
            status.accessories = value
        else:
            raise ValueError(f"unknown status field {key!r}")
    if status.mpos is None and status.wpos is None:
        raise ValueError("status report without MPos or WPos")
    return status


def stored_chars(line: str) -> int:
    """Characters of a line GRBL stores in its 80-byte line buffer: no whitespace, no comments."""
    n = 0
    in_paren = False
    for c in line:
        if in_paren:
            in_paren = c != ")"
        elif c == "(":
            in_paren = True
        elif c == ";":
            break
        elif c > " ":
            n += 1
    return n


BANNER_RE = re.compile(r"^Grbl (\d+\.\d+[a-z]?) \['\$' for help\]$")
PUSH_RE = re.compile(r"^\[(MSG|GC|HLP|VER|OPT|echo|G5[4-9]|G28|G30|G92|TLO|PRB):(.*)\]$")
SETTING_RE = re.compile(r"^\$(\d+)=([-+]?[\d.]+)$")
STARTUP_RE = re.compile(r"^\$N\d=.*$")
