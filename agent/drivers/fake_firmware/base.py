"""Shared machinery of the firmware emulators: fault knobs, the in-process port, the board registry.

An emulator is a board that lives on after its port closes (EEPROM, position, a spinning turntable),
so a test can unplug it, replug it and reopen it. Boards are kept by ``(scheme, name)``: the URL
``grblsim://gantry1?time_scale=0.01`` always reaches the same board ``gantry1`` in this process.

Fault knobs (``Faults``) apply to what the board sends and can be set from the URL query or at run time
(``board(scheme, name).faults.garble_lines = 1``). Each knob is deterministic: it hits the next lines.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, fields
from typing import Any
from urllib.parse import parse_qs, urlparse

import serial

from agent.errors import ConfigError


@dataclass
class Faults:
    """What goes wrong on the wire. Counters count down as lines are hit."""

    drop_bytes: int = 0  # the next line loses this many bytes from its middle (its terminator survives)
    garble_lines: int = 0  # the next N lines get characters replaced by junk
    partial_lines: int = 0  # the next N lines are cut short: no terminator, the rest is never sent
    silent: bool = False  # the board sends nothing at all (it still obeys commands)
    late_banner_s: float = 0.0  # the boot banner comes this long (unscaled seconds) after power-up/reset
    error_next: int = 0  # the next line command is answered with this error code instead of running
    error_mid_move: int = 0  # halfway through the next move, the pending line/request gets this error code
    alarm_mid_move: int = 0  # this alarm code is raised halfway through the next move
    disconnect_mid_move: bool = False  # the board is unplugged halfway through the next move
    hang_mid_move: bool = False  # the board goes silent (firmware hang) halfway through the next move

    def set(self, **values: Any) -> None:
        names = {f.name: f.type for f in fields(self)}
        for key, value in values.items():
            if key not in names:
                raise KeyError(f"unknown fault knob {key!r}; knobs: {', '.join(sorted(names))}")
            setattr(self, key, value)


FAULT_TYPES = {
    "drop_bytes": int,
    "garble_lines": int,
    "partial_lines": int,
    "silent": lambda v: v in ("1", "true", "yes"),
    "late_banner_s": float,
    "error_next": int,
    "error_mid_move": int,
    "alarm_mid_move": int,
    "disconnect_mid_move": lambda v: v in ("1", "true", "yes"),
    "hang_mid_move": lambda v: v in ("1", "true", "yes"),
}


class Board:
    """Base of every emulator: output with faults, power state, time scale, the attached port."""

    line_end = b"\n"

    def __init__(self, name: str, params: dict[str, str]):
        self.name = name
        self.params = params
        self.time_scale = float(params.get("time_scale", 1.0))
        self.faults = Faults()
        self.faults.set(**{k: FAULT_TYPES[k](v) for k, v in params.items() if k in FAULT_TYPES})
        self.lock = threading.RLock()
        self.port: SimPort | None = None
        self.unplugged = False
        self.powered_at = time.monotonic()
        self.lines_sent = 0
        self.rx_log: list[bytes] = []

    # -- time ---------------------------------------------------------------------------------
    def now(self) -> float:
        """Board time in seconds: real time divided by the time scale (0.01 = 100x faster)."""
        return time.monotonic() / self.time_scale

    def real(self, board_seconds: float) -> float:
        return board_seconds * self.time_scale

    # -- power --------------------------------------------------------------------------------
    def unplug(self) -> None:
        """The USB cable is pulled: the port dies and the board loses power (volatile state is gone)."""
        with self.lock:
            self.unplugged = True
            port = self.port
            self.port = None
            self.power_off()
        if port is not None:
            port.lose()

    def replug(self) -> None:
        with self.lock:
            self.unplugged = False

    def power_off(self) -> None:
        """Forget volatile state (override in boards)."""

    def attach(self, port: SimPort) -> None:
        with self.lock:
            if self.unplugged:
                raise serial.SerialException(f"could not open port {self.name}: no such device (unplugged)")
            self.port = port
            self.on_open()

    def detach(self, port: SimPort) -> None:
        with self.lock:
            if self.port is port:
                self.port = None

    def on_open(self) -> None:
        """Called when the host opens the port (GRBL's Arduino resets on DTR here)."""

    def receive(self, data: bytes) -> None:
        raise NotImplementedError

    # -- output -------------------------------------------------------------------------------
    def send_line(self, text: str | bytes) -> None:
        data = text.encode("ascii") if isinstance(text, str) else text
        self.send_raw(self._apply_faults(data + self.line_end))

    def send_raw(self, data: bytes) -> None:
        with self.lock:
            port = self.port
            if port is None or self.unplugged or self.faults.silent or not data:
                return
            self.lines_sent += 1
        port.deliver(data)

    def _apply_faults(self, line: bytes) -> bytes:
        f = self.faults
        if f.partial_lines > 0:
            f.partial_lines -= 1
            return line[: max(1, (len(line) - len(self.line_end)) // 2)]
        if f.drop_bytes > 0:
            body, end = line[: -len(self.line_end)], self.line_end
            n = min(f.drop_bytes, max(0, len(body) - 1))
            f.drop_bytes = 0
            mid = max(1, (len(body) - n) // 2)
            line = body[:mid] + body[mid + n :] + end
        if f.garble_lines > 0:
            f.garble_lines -= 1
            body = bytearray(line[: -len(self.line_end)])
            for i in range(0, len(body), 2):
                body[i] = 0x7E if body[i] != 0x7E else 0x23  # '~' / '#': never a valid reply
            line = bytes(body) + self.line_end
        return line


class SimPort(serial.SerialBase):
    """A pyserial port whose other end is a ``Board`` in this process."""

    scheme = ""
    board_class: type[Board] = Board

    def __init__(self, *args: Any, **kwargs: Any):
        self._rx: queue.Queue[bytes] = queue.Queue()
        self._pending = bytearray()
        self._lost = False
        self.board: Board | None = None
        super().__init__(*args, **kwargs)

    def open(self) -> None:
        if self.is_open:
            raise serial.SerialException("port already open")
        name, params = parse_url(self.portstr, self.scheme)
        board = get_board(self.scheme, name, params, self.board_class)
        self._lost = False
        self._rx = queue.Queue()
        self._pending.clear()
        self.is_open = True
        try:
            board.attach(self)
        except serial.SerialException:
            self.is_open = False
            raise
        self.board = board

    def close(self) -> None:
        if self.board is not None:
            self.board.detach(self)
        self.board = None
        self.is_open = False

    def _reconfigure_port(self) -> None:
        pass

    # -- board side ---------------------------------------------------------------------------
    def deliver(self, data: bytes) -> None:
        self._rx.put(data)

    def lose(self) -> None:
        self._lost = True
        self._rx.put(b"")  # wake a blocked reader

    # -- host side ----------------------------------------------------------------------------
    def _check(self) -> None:
        if not self.is_open:
            raise serial.PortNotOpenError()
        if self._lost:
            raise serial.SerialException(
                "device reports readiness to read but returned no data (device disconnected?)"
            )

    @property
    def in_waiting(self) -> int:
        self._check()
        self._drain_queue()
        return len(self._pending)

    def _drain_queue(self) -> None:
        while True:
            try:
                self._pending += self._rx.get_nowait()
            except queue.Empty:
                return

    def read(self, size: int = 1) -> bytes:
        self._check()
        end = None if self._timeout is None else time.monotonic() + self._timeout
        while True:
            self._drain_queue()
            if self._pending:
                out = bytes(self._pending[:size])
                del self._pending[:size]
                return out
            self._check()
            wait = None if end is None else end - time.monotonic()
            if wait is not None and wait <= 0:
                return b""
            try:
                self._pending += self._rx.get(timeout=wait)
            except queue.Empty:
                return b""

    def write(self, data: bytes) -> int:
        self._check()
        board = self.board
        if board is None:
            raise serial.SerialException("no board attached")
        data = bytes(data)
        board.receive(data)
        return len(data)

    def reset_input_buffer(self) -> None:
        self._drain_queue()
        self._pending.clear()

    def reset_output_buffer(self) -> None:
        pass

    @property
    def out_waiting(self) -> int:
        return 0

    def _update_dtr_state(self) -> None:
        pass

    def _update_rts_state(self) -> None:
        pass

    def _update_break_state(self) -> None:
        pass


def parse_url(url: str, scheme: str) -> tuple[str, dict[str, str]]:
    parts = urlparse(url)
    if parts.scheme.lower() != scheme:
        raise serial.SerialException(f"expected a {scheme}:// URL, got {url!r}")
    name = parts.netloc or parts.path.strip("/") or "default"
    params = {k: v[-1] for k, v in parse_qs(parts.query).items()}
    return name, params


_BOARDS: dict[tuple[str, str], Board] = {}
_BOARDS_LOCK = threading.Lock()


def get_board(
    scheme: str, name: str, params: dict[str, str] | None = None, cls: type[Board] | None = None
) -> Board:
    """The board behind ``<scheme>://<name>``, created on first use with the URL's parameters."""
    with _BOARDS_LOCK:
        board = _BOARDS.get((scheme, name))
        if board is None:
            if cls is None:
                raise KeyError(f"no emulated board {scheme}://{name}")
            board = cls(name, params or {})
            _BOARDS[(scheme, name)] = board
        return board


def board(url: str) -> Any:
    """The emulator behind a fake-firmware URL (tests use it to inject faults and read true state)."""
    parts = urlparse(url)
    return get_board(parts.scheme.lower(), parts.netloc or parts.path.strip("/") or "default")


def forget_boards() -> None:
    """Drop every emulated board (each stops its threads)."""
    with _BOARDS_LOCK:
        boards = list(_BOARDS.values())
        _BOARDS.clear()
    for b in boards:
        stop = getattr(b, "shutdown", None)
        if stop:
            stop()


def bad_param(url: str, what: str) -> ConfigError:
    return ConfigError(url, [("", what)])
