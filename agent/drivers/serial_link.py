"""The one serial link layer: every serial driver talks through a ``SerialLink``.

It wraps ``serial.serial_for_url`` so a real port (``/dev/ttyUSB0``, ``/dev/serial/by-id/...``, a pty path),
``loop://``, ``socket://`` and the in-process fake firmware (``grblsim://``, ``mcusim://``, ``irsim://``)
behave the same. What pyserial does not give, and drivers need:

- line framing with one overall deadline per reply (pyserial's ``readline`` timeout restarts on every
  byte, so a device trickling garbage would never time out);
- a bounded input buffer: a line longer than ``max_line`` bytes is garbage, not something to grow on;
- write timeouts mapped to ``DeviceTimeout``, vanished ports to ``DeviceDisconnected``;
- an in-memory traffic record (the last exchanges go into error reports) and an optional traffic log;
- explicit ``open``/``close`` and a reconnect policy that motion drivers use to refuse silent reconnects.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from enum import StrEnum
from pathlib import Path
from typing import Any

import serial
import structlog

from agent.errors import DeviceDisconnected, DeviceTimeout, ProtocolError

log = structlog.get_logger("phenorig.serial")

FAKE_FIRMWARE_PACKAGE = "agent.drivers.fake_firmware"
if FAKE_FIRMWARE_PACKAGE not in serial.protocol_handler_packages:
    # makes grblsim://, mcusim:// and irsim:// URLs open an in-process emulator
    serial.protocol_handler_packages.append(FAKE_FIRMWARE_PACKAGE)


class ReconnectPolicy(StrEnum):
    """When a driver may reopen a lost port by itself."""

    NEVER = "never"  # report the loss and stay faulted until someone calls open() again
    IDLE = "idle"  # reopen at the start of the next operation (between plan steps), never mid-operation


class SerialLink:
    """A framed, deadline-bounded serial connection owned by one device driver.

    Reads are meant to come from one thread (a driver's reader thread or its only caller); writes may
    come from several (real-time bytes such as GRBL's ``!`` are written while a reply is awaited).
    """

    def __init__(
        self,
        device: str,
        url: str,
        baudrate: int = 115200,
        *,
        newline: bytes = b"\n",
        write_timeout_s: float = 1.0,
        max_line: int = 512,
        traffic_log: str | Path | None = None,
        poll_s: float = 0.02,
        dsrdtr: bool | None = None,
    ):
        self.device = device
        self.url = url
        self.baudrate = baudrate
        self.newline = newline
        self.write_timeout_s = write_timeout_s
        self.max_line = max_line
        self.poll_s = poll_s
        self.traffic: deque[tuple[float, str, bytes]] = deque(maxlen=200)
        self.traffic_log = Path(traffic_log).expanduser() if traffic_log else None
        self.bytes_in = 0
        self.bytes_out = 0
        self.opens = 0
        self._dsrdtr = dsrdtr
        self._port: serial.SerialBase | None = None
        self._buffer = bytearray()
        self._write_lock = threading.Lock()
        self._read_lock = threading.Lock()
        self._log_file: Any = None

    # -- lifecycle ----------------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self._port is not None and self._port.is_open

    def open(self) -> None:
        """Open the port (closing any previous handle). Raises ``DeviceDisconnected`` if it is absent."""
        self.close()
        try:
            port = serial.serial_for_url(
                self.url,
                baudrate=self.baudrate,
                timeout=self.poll_s,
                write_timeout=self.write_timeout_s,
                do_not_open=True,
            )
            if self._dsrdtr is not None:
                port.dsrdtr = self._dsrdtr
            port.open()
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DeviceDisconnected(self.device, f"cannot open serial port {self.url}: {exc}") from exc
        self._port = port
        self._buffer.clear()
        self.opens += 1
        if self.traffic_log is not None and self._log_file is None:
            self.traffic_log.parent.mkdir(parents=True, exist_ok=True)
            self._log_file = self.traffic_log.open("a", encoding="utf-8")
        self._record("open", self.url.encode())

    def close(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                pass
            self._record("close", b"")
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None

    def _require_port(self) -> serial.SerialBase:
        port = self._port
        if port is None or not port.is_open:
            raise DeviceDisconnected(self.device, f"serial port {self.url} is not open")
        return port

    # -- traffic record -----------------------------------------------------------------------
    def _record(self, direction: str, data: bytes) -> None:
        t = time.time()
        self.traffic.append((t, direction, bytes(data)))
        if self._log_file is not None:
            try:
                self._log_file.write(f"{t:.6f} {direction} {data!r}\n")
                self._log_file.flush()
            except (OSError, ValueError):
                pass

    def recent_traffic(self, n: int = 8) -> str:
        """The last exchanges, for error messages: ``>`` sent, ``<`` received."""
        items = list(self.traffic)[-n:]
        marks = {"tx": ">", "rx": "<"}
        return " ".join(f"{marks.get(d, d)}{data!r}" for _, d, data in items)

    # -- writing ------------------------------------------------------------------------------
    def write(self, data: bytes) -> None:
        """Write all of ``data`` within the write timeout."""
        port = self._require_port()
        with self._write_lock:
            try:
                port.write(data)
            except serial.SerialTimeoutException as exc:
                raise DeviceTimeout(
                    self.device, f"write to {self.url} timed out after {self.write_timeout_s:.2f} s"
                ) from exc
            except (serial.SerialException, OSError) as exc:
                self._mark_lost()
                raise DeviceDisconnected(self.device, f"serial port {self.url} lost on write: {exc}") from exc
        self.bytes_out += len(data)
        self._record("tx", data)

    def write_line(self, text: str) -> None:
        self.write(text.encode("ascii") + self.newline)

    def _mark_lost(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except Exception:
                pass
        self._record("lost", b"")

    # -- reading ------------------------------------------------------------------------------
    def read_line(self, timeout: float) -> bytes | None:
        """The next complete line (terminator and a trailing ``\\r`` stripped) or ``None`` at the deadline.

        The deadline is overall: bytes arriving do not extend it. An incomplete line stays buffered for
        the next call (use ``partial`` to see it). Raises ``ProtocolError`` when more than ``max_line``
        bytes arrive without a terminator (the buffer is then discarded, so the next line can resync).
        """
        end = time.monotonic() + max(0.0, timeout)
        with self._read_lock:
            while True:
                line = self._take_line()
                if line is not None:
                    return line
                remaining = end - time.monotonic()
                if remaining <= 0:
                    return None
                self._fill(min(remaining, self.poll_s))

    def read_bytes(self, n: int, timeout: float) -> bytes:
        """Up to ``n`` raw bytes (for binary protocols), waiting at most ``timeout`` overall."""
        end = time.monotonic() + max(0.0, timeout)
        with self._read_lock:
            while len(self._buffer) < n:
                remaining = end - time.monotonic()
                if remaining <= 0:
                    break
                self._fill(min(remaining, self.poll_s), limit=n - len(self._buffer))
            out = bytes(self._buffer[:n])
            del self._buffer[:n]
            return out

    @property
    def partial(self) -> bytes:
        """Bytes received after the last complete line (a partial line), for error messages."""
        return bytes(self._buffer)

    def expect_line(self, timeout: float, what: str) -> bytes:
        """Like ``read_line`` but a missing line is a ``DeviceTimeout`` that says what was awaited."""
        line = self.read_line(timeout)
        if line is None:
            tail = f"; partial line {self.partial!r}" if self._buffer else ""
            raise DeviceTimeout(self.device, f"no {what} within {timeout:.2f} s{tail}")
        return line

    def discard_input(self) -> None:
        """Forget everything buffered (after a reset, before a resync)."""
        with self._read_lock:
            self._buffer.clear()
            port = self._port
            if port is not None:
                try:
                    port.reset_input_buffer()
                except (serial.SerialException, OSError):
                    pass

    def _take_line(self) -> bytes | None:
        idx = self._buffer.find(self.newline)
        if idx < 0:
            if len(self._buffer) > self.max_line:
                junk = bytes(self._buffer[:64])
                self._buffer.clear()
                raise ProtocolError(
                    self.device,
                    f"more than {self.max_line} bytes without a line end (starts {junk!r}); input discarded",
                )
            return None
        line = bytes(self._buffer[:idx])
        del self._buffer[: idx + len(self.newline)]
        if idx > self.max_line:
            raise ProtocolError(
                self.device, f"line of {idx} bytes exceeds {self.max_line} (starts {line[:64]!r})"
            )
        return line.rstrip(b"\r")

    def _fill(self, wait_s: float, limit: int | None = None) -> None:
        port = self._require_port()
        try:
            port.timeout = max(0.001, wait_s)
            waiting = port.in_waiting
            size = max(1, waiting)
            if limit is not None:
                size = min(size, limit)
            data = port.read(min(size, self.max_line + 1))
        except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
            # pyserial raises TypeError/AttributeError from a port closed under it by another thread
            self._mark_lost()
            raise DeviceDisconnected(self.device, f"serial port {self.url} lost on read: {exc}") from exc
        if data:
            self.bytes_in += len(data)
            self._record("rx", data)
            self._buffer += data


def wait_until(predicate: Any, timeout: float, poll_s: float = 0.005) -> bool:
    """Poll ``predicate`` until it is true or ``timeout`` passes (for waits on device-side state)."""
    end = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() >= end:
            return False
        time.sleep(poll_s)
