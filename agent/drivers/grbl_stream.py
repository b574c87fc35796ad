"""The GRBL driver's streaming half (a mixin of ``GrblGantry``): the reader thread that sorts what GRBL
sends (``ok``/``error:N`` for the oldest outstanding line, status reports, alarms, push messages,
banners) and character-counted sending against GRBL's 128-byte receive buffer."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import structlog

from agent.drivers.grbl_protocol import (
    BANNER_RE,
    LINE_BUFFER_BYTES,
    POSITION_KEPT_ALARMS,
    PUSH_RE,
    RX_BUFFER_BYTES,
    SETTING_RE,
    STARTUP_RE,
    GrblStatus,
    grbl_alarm,
    grbl_error,
    parse_status,
    stored_chars,
)
from agent.errors import (
    DeviceDisconnected,
    DeviceError,
    DeviceTimeout,
    LimitError,
    MotionFault,
    ProtocolError,
)

log = structlog.get_logger("phenorig.grbl")


@dataclass
class _Pending:
    line: str
    nbytes: int
    done: threading.Event = field(default_factory=threading.Event)
    error: DeviceError | None = None
    lines: list[str] = field(default_factory=list)


class GrblStream:
    """Reader thread and line streaming; the state lives on ``GrblGantry`` (set in its ``__init__``)."""

    # -- the reader thread --------------------------------------------------------------------
    def _read_loop(self) -> None:
        while not self._reader_stop.is_set():
            try:
                raw = self.link.read_line(0.05)
            except DeviceError as exc:  # lost port or unframed garbage
                self._set_fault(exc)
                if isinstance(exc, DeviceDisconnected):
                    return
                continue
            if raw is None:
                continue
            try:
                self._dispatch(raw.decode("ascii"))
            except (UnicodeDecodeError, ValueError) as exc:
                if not self._synced:  # bootloader noise before the banner is not a fault
                    log.debug("ignored bytes before the banner", device=self.name, data=repr(raw))
                    continue
                self._set_fault(ProtocolError(self.name, f"garbage from GRBL: {raw!r} ({exc})"))

    def _set_fault(self, exc: DeviceError) -> None:
        with self._cond:
            if self._fault is None or isinstance(exc, (DeviceDisconnected, MotionFault)):
                self._fault = exc
            for p in self._pending:
                p.error = p.error or exc
                p.done.set()
            self._pending.clear()
            self._cond.notify_all()
        self.faults += 1
        log.warning("grbl fault", device=self.name, error=str(exc))

    def _dispatch(self, line: str) -> None:
        line = line.strip()
        if not line:
            return
        if line == "ok" or line.startswith("error:"):
            code = None if line == "ok" else int(line[6:])  # garbled: a fault before any line is taken off
            with self._cond:
                if not self._pending and self._orphan_replies:
                    # GRBL answers the line it was running when a reset or alarm aborted it
                    self.orphans += 1
                    log.debug("reply for a line aborted by a reset", device=self.name, line=line)
                    return
                if not self._pending:
                    raise ValueError("reply with no command outstanding")
                p = self._pending.popleft()
                if code is not None:
                    p.error = grbl_error(self.name, code, p.line)
                p.done.set()
                self._cond.notify_all()
            return
        if line.startswith("<"):
            status = parse_status(line)
            with self._cond:
                self._status_seq += 1
                status.seq = self._status_seq
                if status.wco is not None:
                    self.wco = status.wco
                self.status = status
                self._cond.notify_all()
            return
        if line.startswith("ALARM:"):
            code = int(line[6:])
            with self._cond:
                self._orphan_replies = True
                self._lock_msgs_at_alarm = self._lock_msgs
            self.alarm = code
            self.alarm_at = time.monotonic()
            if code not in POSITION_KEPT_ALARMS:
                self.homed = False
            self.confirmed = None
            self._set_fault(grbl_alarm(self.name, code))
            return
        if BANNER_RE.match(line):
            with self._cond:
                self._synced = True
                self._banners += 1
                self._orphan_replies = False
                reset = MotionFault(
                    self.name, "GRBL was reset (motion stopped); the outstanding lines were discarded"
                )
                for p in self._pending:
                    p.error = p.error or reset
                    p.done.set()
                self._pending.clear()
                self._cond.notify_all()
            return
        if line.startswith(">") and (line.endswith(":ok") or ":error:" in line):
            # a startup block ($N0/$N1) ran after a reset: ">G54G21:ok" or ">G54G21:error:N"
            self.messages.append(line)
            if ":error:" in line:
                log.warning("GRBL startup block failed", device=self.name, line=line)
            return
        m = PUSH_RE.match(line)
        if m or SETTING_RE.match(line) or STARTUP_RE.match(line):
            if m and m.group(1) == "MSG":
                self.messages.append(m.group(2))
                if m.group(2) == "Reset to continue":
                    with self._cond:
                        self._lock_msgs += 1
                        self._cond.notify_all()
                    return
            with self._cond:
                if self._pending:
                    self._pending[0].lines.append(line)
            return
        raise ValueError("not a GRBL 1.1 message")

    # -- sending ------------------------------------------------------------------------------
    def _check_fault(self) -> None:
        if self._fault is not None:
            raise self._fault

    def realtime(self, byte: bytes) -> None:
        """Send a real-time command byte (``?``, ``!``, ``~``, 0x18, 0x85, overrides)."""
        self.link.write(byte)

    def send_line(self, line: str, timeout: float | None = None) -> _Pending:
        """Queue a line under character counting; returns its pending reply (not waited for)."""
        data = (line + "\n").encode("ascii")
        stored = stored_chars(line)
        if stored >= LINE_BUFFER_BYTES:
            raise LimitError(
                self.name,
                f"line of {stored} characters (spaces and comments not counted) exceeds GRBL's "
                f"{LINE_BUFFER_BYTES}-byte line buffer (error:11); nothing was sent",
            )
        deadline = time.monotonic() + (timeout if timeout is not None else self.options.reply_timeout_s)
        p = _Pending(line, len(data))
        with self._cond:
            while True:
                self._check_fault()
                used = sum(q.nbytes for q in self._pending)
                if used + p.nbytes <= RX_BUFFER_BYTES - 1:
                    break
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise DeviceTimeout(self.name, f"GRBL's receive buffer did not drain for {line!r}")
                self._cond.wait(min(remaining, 0.1))
            self._pending.append(p)
        try:
            self.link.write(data)
        except DeviceError as exc:
            self._set_fault(exc)
            raise
        return p

    def _await(self, p: _Pending, timeout: float, what: str | None = None) -> list[str]:
        if not p.done.wait(timeout):
            tail = f"; partial line {self.link.partial!r}" if self.link.partial else ""
            exc = DeviceTimeout(self.name, f"no reply to {what or p.line!r} within {timeout:.2f} s{tail}")
            # a missing ok leaves the character count out of step with GRBL: fault until recover()
            self._set_fault(exc)
            raise exc
        if p.error is not None:
            raise p.error
        return p.lines

    def command(self, line: str, timeout: float | None = None) -> list[str]:
        """Send one line and wait for its ``ok``; returns the lines GRBL pushed before it."""
        t = timeout if timeout is not None else self.options.reply_timeout_s
        return self._await(self.send_line(line, t), t)

    def stream(self, lines: list[str], timeout: float | None = None) -> None:
        """Stream several lines with character counting; waits for every ``ok``."""
        t = timeout if timeout is not None else self.options.reply_timeout_s
        pending = [self.send_line(line, t) for line in lines]
        for p in pending:
            self._await(p, t)

    def query_status(self, timeout: float | None = None, *, despite_fault: bool = False) -> GrblStatus:
        """Send ``?`` and wait for a report newer than the request."""
        timeout = timeout if timeout is not None else self.options.status_timeout_s
        with self._cond:
            seq = self._status_seq
        self.realtime(b"?")
        with self._cond:
            self._cond.wait_for(
                lambda: self._status_seq > seq or (self._fault is not None and not despite_fault), timeout
            )
            if self._status_seq > seq:
                return self.status  # type: ignore[return-value]
            if not despite_fault:
                self._check_fault()
        tail = f"; partial line {self.link.partial!r}" if self.link.partial else ""
        raise DeviceTimeout(self.name, f"no status report within {timeout:.2f} s of '?' (GRBL silent){tail}")
