"""The PhenoRig MCU line protocol (``docs/mcu_protocol.md``): framing, checksum, request ids, the client.

Every frame is one ASCII line ``<body>*<CRC>\\n``; CRC is CRC-8 (polynomial 0x07, init 0) of the body as
two upper-case hex digits. Bodies::

    host -> board   <id> <VERB> [key=value ...]          id: 1..65535, echoed in the reply
    board -> host   <id> OK [key=value ...]
                    <id> ERR <code> <text>
                    ! <EVENT> [key=value ...]            asynchronous (HELLO at boot, DONE, ALARM ...)

``McuClient`` owns the link and a reader thread; ``request()`` sends one frame and waits (with one
overall deadline) for the reply carrying its id; events go to the driver's ``on_event`` callback.
"""

from __future__ import annotations

import itertools
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import structlog
from pydantic import BaseModel, ConfigDict, Field

from agent.drivers.base import SafeStateMixin
from agent.drivers.serial_link import ReconnectPolicy, SerialLink
from agent.errors import DeviceDisconnected, DeviceError, DeviceRejected, DeviceTimeout, ProtocolError

log = structlog.get_logger("phenorig.mcu")

PROTOCOL_VERSION = 1
MAX_FRAME = 240

ERROR_CODES: dict[int, str] = {
    1: "bad frame (checksum, length or syntax)",
    2: "unknown verb",
    3: "bad or missing argument",
    4: "busy (an operation is in progress)",
    5: "not homed",
    6: "out of range",
    7: "alarm active (clear it first)",
    8: "duty-cycle or thermal limit",
    9: "not armed",
    10: "hardware fault",
}


def crc8(data: bytes) -> int:
    """CRC-8, polynomial x^8 + x^2 + x + 1 (0x07), initial value 0, no reflection (CRC-8/SMBUS)."""
    crc = 0
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def format_value(value: Any) -> str:
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return f"{value:.6g}" if abs(value) < 1e6 else f"{value:.1f}"
    if isinstance(value, (list, tuple)):
        return ",".join(format_value(v) for v in value)
    text = str(value)
    if not text or any(c.isspace() or c in "*=" for c in text):
        raise ValueError(f"value {text!r} cannot go on the wire (no spaces, '*' or '=')")
    return text


def encode(body: str) -> bytes:
    raw = body.encode("ascii")
    if len(raw) + 4 > MAX_FRAME:
        raise ValueError(f"frame of {len(raw) + 4} bytes exceeds {MAX_FRAME}")
    return raw + b"*" + f"{crc8(raw):02X}".encode() + b"\n"


def request_body(rid: int, verb: str, args: dict[str, Any]) -> str:
    return " ".join([str(rid), verb, *(f"{k}={format_value(v)}" for k, v in args.items() if v is not None)])


@dataclass
class Frame:
    """A decoded frame: ``rid`` is None for events (``!``)."""

    rid: int | None
    word: str  # OK / ERR / the event or verb name
    args: dict[str, str] = field(default_factory=dict)
    positional: list[str] = field(default_factory=list)


def decode(line: bytes) -> Frame:
    """Check the CRC and split a frame (without its ``\\n``). Raises ``ValueError`` for any defect."""
    line = line.rstrip(b"\r")
    star = line.rfind(b"*")
    if star < 0 or len(line) - star != 3:
        raise ValueError("no *CRC at the end")
    body, crc_text = line[:star], line[star + 1 :]
    try:
        crc = int(crc_text, 16)
    except ValueError:
        raise ValueError(f"CRC {crc_text!r} is not hex") from None
    if crc != crc8(body):
        raise ValueError(f"CRC mismatch: frame says {crc:02X}, body gives {crc8(body):02X}")
    text = body.decode("ascii")
    parts = text.split(" ")
    if len(parts) < 2:
        raise ValueError("frame has no verb")
    rid: int | None
    if parts[0] == "!":
        rid = None
    elif parts[0].isdigit():
        rid = int(parts[0])
    else:
        raise ValueError(f"bad id {parts[0]!r}")
    frame = Frame(rid=rid, word=parts[1])
    for part in parts[2:]:
        key, sep, value = part.partition("=")
        if sep:
            frame.args[key] = value
        else:
            frame.positional.append(part)
    return frame


class McuError(DeviceRejected):
    """The board answered ``ERR <code> <text>``."""


def floats(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split(","))


def reply_numbers(
    device: str, reply: dict[str, str], key: str, count: int, kind: type = float, default: Any = None
) -> tuple[Any, ...]:
    """``reply[key]`` as ``count`` finite numbers of ``kind``. A frame that lost bytes can still pass its
    CRC-8 (1 in 256), so a value that does not read is the link's fault: typed, and naming the device."""
    text = reply.get(key)
    if text is None and default is not None:
        return (default,) * count
    try:
        values = tuple(kind(v) for v in str(text).split(","))
    except ValueError:
        raise ProtocolError(device, f"reply field {key}={text!r} does not read as {kind.__name__}") from None
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise ProtocolError(device, f"reply field {key}={text!r} is not {count} finite number(s)")
    return values


def reply_number(
    device: str, reply: dict[str, str], key: str, kind: type = float, default: Any = None
) -> Any:
    return reply_numbers(device, reply, key, 1, kind, default)[0]


UNKNOWN_ALARM = 99  # an ALARM whose code did not survive the wire is still an alarm


def event_alarm_code(frame: Frame) -> int:
    code = frame.args.get("code", "0")
    return int(code) if code.isdigit() else UNKNOWN_ALARM


@dataclass
class _Waiter:
    done: threading.Event = field(default_factory=threading.Event)
    frame: Frame | None = None
    error: DeviceError | None = None


class McuClient:
    """Request/reply over a ``SerialLink`` with a reader thread; events go to ``on_event``."""

    def __init__(
        self,
        device: str,
        link: SerialLink,
        board_kind: str,
        on_event: Callable[[Frame], None] | None = None,
        reply_timeout_s: float = 1.0,
        hello_timeout_s: float = 3.0,
    ):
        self.device = device
        self.link = link
        self.board_kind = board_kind
        self.on_event = on_event
        self.reply_timeout_s = reply_timeout_s
        self.hello_timeout_s = hello_timeout_s
        self.hello: dict[str, str] = {}
        self.fault: DeviceError | None = None
        self.resets = 0
        self._ids = itertools.count(1)
        self._waiters: dict[int, _Waiter] = {}
        self._lock = threading.Lock()
        self._reader: threading.Thread | None = None
        self._stop = threading.Event()

    # -- lifecycle ----------------------------------------------------------------------------
    def open(self) -> dict[str, str]:
        """Open the link, start the reader and say HELLO (retried until the board has booted)."""
        self.close()
        self.link.open()
        self.fault = None
        self._stop.clear()
        self._reader = threading.Thread(target=self._read_loop, name=f"mcu-{self.device}", daemon=True)
        self._reader.start()
        try:
            return self.handshake()
        except Exception:
            self.close()
            raise

    def handshake(self) -> dict[str, str]:
        attempt_s = min(self.reply_timeout_s, 0.15)  # a booted board answers in milliseconds
        end = time.monotonic() + self.hello_timeout_s
        last: DeviceError | None = None
        while True:
            try:
                reply = self.request("HELLO", timeout=min(attempt_s, max(0.01, end - time.monotonic())))
                break
            except DeviceTimeout as exc:  # still booting (requests are ignored until then): ask again
                last = exc
            if time.monotonic() >= end:
                raise DeviceTimeout(
                    self.device,
                    f"no HELLO reply within {self.hello_timeout_s:.1f} s on {self.link.url} ({last})",
                )
        proto = reply.get("proto", "")
        if not proto.isdigit() or int(proto) != PROTOCOL_VERSION:
            raise ProtocolError(
                self.device, f"board speaks protocol {proto!r}, this driver speaks {PROTOCOL_VERSION}"
            )
        if reply.get("board") != self.board_kind:
            raise DeviceRejected(
                self.device,
                f"the board on {self.link.url} is a {reply.get('board')!r}, expected a {self.board_kind!r}",
            )
        self.hello = reply
        return reply

    def close(self) -> None:
        self._stop.set()
        t = self._reader
        if t is not None and t is not threading.current_thread():
            t.join(2.0)
        self._reader = None
        self.link.close()

    # -- reading ------------------------------------------------------------------------------
    def _read_loop(self) -> None:
        while not self._stop.is_set():
            try:
                raw = self.link.read_line(0.05)
            except DeviceError as exc:
                self._fail_all(exc)
                if isinstance(exc, DeviceDisconnected):
                    return
                continue
            if raw is None or not raw.strip():
                continue
            try:
                frame = decode(raw)
            except (ValueError, UnicodeDecodeError) as exc:
                self._fail_all(ProtocolError(self.device, f"bad frame {raw!r}: {exc}"))
                continue
            if frame.rid is None:
                if frame.word == "HELLO":
                    self.resets += 1
                if self.on_event is not None:
                    try:
                        self.on_event(frame)
                    except Exception:
                        log.exception("event handler failed", device=self.device, event=frame.word)
                continue
            with self._lock:
                waiter = self._waiters.pop(frame.rid, None)
            if waiter is None:
                log.warning("reply to no outstanding request", device=self.device, frame=raw)
                continue
            waiter.frame = frame
            waiter.done.set()

    def _fail_all(self, exc: DeviceError) -> None:
        """A corrupt frame may have been anyone's reply: every outstanding request fails with it."""
        with self._lock:
            if isinstance(exc, DeviceDisconnected) or self.fault is None:
                self.fault = exc
            waiters = list(self._waiters.values())
            self._waiters.clear()
        for w in waiters:
            w.error = exc
            w.done.set()
        log.warning("mcu link fault", device=self.device, error=str(exc))

    # -- requests -----------------------------------------------------------------------------
    def request(self, verb: str, timeout: float | None = None, **args: Any) -> dict[str, str]:
        """Send one request; returns the reply's key=value arguments. ``ERR`` raises ``McuError``."""
        return self.request_with_id(verb, timeout, **args)[1]

    def request_with_id(
        self, verb: str, timeout: float | None = None, **args: Any
    ) -> tuple[int, dict[str, str]]:
        """Like ``request`` but also returns the request id (motion events refer to it)."""
        if isinstance(self.fault, DeviceDisconnected) or not self.link.is_open:
            raise self.fault or DeviceDisconnected(self.device, "serial port is not open")
        timeout = timeout if timeout is not None else self.reply_timeout_s
        with self._lock:
            rid = next(self._ids)
            if rid > 65535:
                self._ids = itertools.count(1)
                rid = next(self._ids)
            waiter = _Waiter()
            self._waiters[rid] = waiter
        try:
            self.link.write(encode(request_body(rid, verb, args)))
        except DeviceError as exc:
            with self._lock:
                self._waiters.pop(rid, None)
            if isinstance(exc, DeviceDisconnected):
                self._fail_all(exc)
            raise
        if not waiter.done.wait(timeout):
            with self._lock:
                self._waiters.pop(rid, None)
            tail = f"; partial line {self.link.partial!r}" if self.link.partial else ""
            raise DeviceTimeout(self.device, f"no reply to {verb} (id {rid}) within {timeout:.2f} s{tail}")
        if waiter.error is not None:
            raise waiter.error
        frame = waiter.frame
        assert frame is not None
        if frame.word == "OK":
            self.fault = None if not isinstance(self.fault, DeviceDisconnected) else self.fault
            return rid, frame.args
        if frame.word == "ERR":
            code = int(frame.positional[0]) if frame.positional and frame.positional[0].isdigit() else None
            text = " ".join(frame.positional[1:]) or ERROR_CODES.get(code or 0, "error")
            meaning = ERROR_CODES.get(code or 0, "unknown error code")
            raise McuError(self.device, f"{verb} refused: ERR {code} {text} ({meaning})", code=code)
        raise ProtocolError(self.device, f"reply {frame.word!r} to {verb} is neither OK nor ERR")


class McuDeviceOptions(BaseModel):
    """Options every MCU-protocol device has."""

    model_config = ConfigDict(extra="forbid")
    port: str = Field(
        description="serial port path or URL, e.g. /dev/ttyACM0 or mcusim://stage1?board=gantry"
    )
    baudrate: int = Field(default=115200, ge=300, le=4_000_000)
    reply_timeout_s: float = Field(default=1.0, gt=0, le=600)
    hello_timeout_s: float = Field(default=3.0, gt=0, le=600)
    status_poll_s: float = Field(default=0.1, gt=0, le=5)
    reconnect: ReconnectPolicy = ReconnectPolicy.NEVER
    traffic_log: str | None = None


class McuDevice(SafeStateMixin):
    """Shared lifecycle of the MCU-protocol drivers: open + HELLO, events, reconnect policy, probe."""

    board_kind = "generic"
    kind = "mcu"

    def __init__(self, name: str, options: Any, ctx: Any = None):
        self.name = name
        self.options = options
        self.link = SerialLink(name, options.port, options.baudrate, traffic_log=options.traffic_log)
        self.client = McuClient(
            name, self.link, self.board_kind, self._on_event, options.reply_timeout_s, options.hello_timeout_s
        )
        self._cond = threading.Condition()
        self._events: list[Frame] = []
        self._open = False
        self._op_lock = threading.RLock()

    def open(self) -> None:
        with self._op_lock:
            self.client.open()
            self._open = True
            self.after_open()

    def after_open(self) -> None:
        """Read the board's config and check it against ours (override)."""

    def close(self) -> None:
        with self._op_lock:
            self._open = False
            self.client.close()

    def _on_event(self, frame: Frame) -> None:
        with self._cond:
            self._events.append(frame)
            del self._events[:-50]
            self._cond.notify_all()
        self.on_event(frame)

    def on_event(self, frame: Frame) -> None:
        pass

    def _wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def ready(self) -> None:
        """Before an operation: open, link up (or reconnect if the policy allows it here)."""
        if not self._open:
            raise DeviceError(self.name, f"{self.board_kind} is not open")
        if isinstance(self.client.fault, DeviceDisconnected) or not self.link.is_open:
            if self.options.reconnect == ReconnectPolicy.IDLE:
                log.info("reconnecting between operations", device=self.name)
                self.client.open()
                self.after_open()
            else:
                raise self.client.fault or DeviceDisconnected(self.name, "serial port lost")

    def request(self, verb: str, timeout: float | None = None, **args: Any) -> dict[str, str]:
        return self.client.request(verb, timeout, **args)

    def probe(self) -> dict[str, Any]:
        info: dict[str, Any] = {
            "device": self.name,
            "kind": self.kind,
            "port": self.options.port,
            "firmware": self.client.hello.get("fw"),
            "board": self.client.hello.get("board"),
            "protocol": self.client.hello.get("proto"),
            "uid": self.client.hello.get("uid"),
        }
        try:
            info.update(self.probe_state())
        except DeviceError as exc:
            info.update(state="unreachable", error=str(exc))
        return info

    def probe_state(self) -> dict[str, Any]:
        return {"state": self.request("STATUS").get("state")}

    def health(self) -> dict[str, Any]:
        return {
            "ok": self._open and self.link.is_open and self.client.fault is None,
            "error": None if self.client.fault is None else str(self.client.fault),
            "board_resets": self.client.resets,
            "reconnects": max(0, self.link.opens - 1),
        }
