"""IR-remote turntable through a serial IR transmitter module (``ir.turntable``).

Cheap turntables only take their remote's IR codes. A USB-TTL IR module (9600 baud) sends an NEC frame for
each 5-byte command ``A1 F1 <address hi> <address lo> <command>`` and acknowledges with ``F1``. The angle is
open loop: rotate for the time the calibrated speed gives, stop, settle. Each move adds to the angle's
uncertainty (speed calibration error times angle, plus command timing jitter times speed, in quadrature),
and the pose reports both. ``calibrate_full_turn`` times a full turn between two passes of a mark.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from agent.drivers.base import CommandArgs, CommandSpec, Role, SafeStateMixin
from agent.drivers.serial_link import SerialLink
from agent.errors import DeviceError, DeviceTimeout, MotionFault, ProtocolError

ACK = 0xF1


class IrCodes(BaseModel):
    model_config = ConfigDict(extra="forbid")
    start: int = Field(ge=0, le=255)
    stop: int = Field(ge=0, le=255)
    reverse: int | None = Field(default=None, ge=0, le=255)
    speed: int | None = Field(default=None, ge=0, le=255, description="code selecting the calibrated speed")


class IrTurntableOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    port: str = Field(description="the IR module's serial port, e.g. /dev/ttyUSB1 or irsim://table")
    baudrate: int = Field(default=9600, ge=300, le=4_000_000)
    address: int = Field(ge=0, le=0xFFFF, description="the remote's NEC address (16 bits)")
    codes: IrCodes
    speed_dps: float = Field(gt=0, le=360, description="calibrated rotation speed, degrees/s")
    speed_uncertainty: float = Field(default=0.01, ge=0, le=1, description="relative error of speed_dps")
    timing_jitter_s: float = Field(default=0.02, ge=0, le=5, description="start/stop command timing jitter")
    settle_s: float = Field(default=0.5, ge=0, le=60)
    ack_timeout_s: float = Field(default=0.5, gt=0, le=60)
    stop_retries: int = Field(default=3, ge=0, le=10)
    time_scale: float = Field(default=1.0, gt=0, le=1.0)


class CalibrateArgs(CommandArgs):
    timeout_s: float = Field(default=120.0, ge=5, le=600, description="wait for each pass of the mark, s")


class IrTurntable(SafeStateMixin):
    role = Role.TURNTABLE
    Options = IrTurntableOptions
    kind = "ir.turntable"

    def __init__(self, name: str, options: IrTurntableOptions, ctx: Any = None):
        self.name = name
        self.options = options
        self.link = SerialLink(name, options.port, options.baudrate, write_timeout_s=0.5)
        self.speed_dps = options.speed_dps
        self.commanded = 0.0
        self.variance = 0.0  # deg^2 since the last zero()
        self.rotating = False
        self.moves = 0
        self.acks = 0
        self._abort = threading.Event()
        self._marks: queue.Queue[float] = queue.Queue(maxsize=8)  # operator "mark passed" presses
        self._lock = threading.RLock()
        self._open = False

    # -- lifecycle ----------------------------------------------------------------------------
    def open(self) -> None:
        self.link.open()
        self._open = True
        try:
            self._send(self.options.codes.stop, retries=self.options.stop_retries)  # a known state
            if self.options.codes.speed is not None:
                self._send(self.options.codes.speed)
        except DeviceError:
            self.link.close()
            self._open = False
            raise

    def close(self) -> None:
        self.safe()
        self._open = False
        self.link.close()

    def _safe(self) -> None:
        self._abort.set()
        if self.link.is_open:
            self._send(self.options.codes.stop, retries=self.options.stop_retries)
            self.rotating = False

    def stop(self) -> None:
        self._abort.set()

    # -- the IR module ------------------------------------------------------------------------
    def _send(self, command: int, retries: int = 0) -> float:
        """Send one IR command; returns ``time.monotonic()`` of its acknowledgement (the module acks
        after the NEC frame has gone out, so start and stop share that latency and it cancels)."""
        frame = bytes([0xA1, 0xF1, self.options.address >> 8, self.options.address & 0xFF, command])
        last: DeviceError | None = None
        for _ in range(retries + 1):
            self.link.discard_input()
            self.link.write(frame)
            ack = self.link.read_bytes(1, self.options.ack_timeout_s)
            if ack == bytes([ACK]):
                self.acks += 1
                return time.monotonic()
            if ack:
                last = ProtocolError(
                    self.name, f"IR module answered {ack.hex()} instead of f1 to {frame.hex()}"
                )
            else:
                last = DeviceTimeout(
                    self.name,
                    f"no acknowledgement from the IR module within "
                    f"{self.options.ack_timeout_s:.2f} s for {frame.hex()}",
                )
        assert last is not None
        raise last

    def _start(self) -> float:
        """Send start; if it is not acknowledged the table may be turning anyway, so stop it."""
        try:
            t_on = self._send(self.options.codes.start)
        except DeviceError:
            try:
                self._send(self.options.codes.stop, retries=self.options.stop_retries)
            except DeviceError:
                pass  # the table may keep turning: the error below is what the caller must act on
            raise
        self.rotating = True
        return t_on

    # -- motion -------------------------------------------------------------------------------
    def angle(self) -> float:
        return self.commanded % 360.0

    def uncertainty_deg(self) -> float:
        return math.sqrt(self.variance)

    def pose(self) -> dict[str, Any]:
        return {
            "turntable_deg": round(self.angle(), 4),
            "turntable_uncertainty_deg": round(self.uncertainty_deg(), 4),
            "turntable_open_loop": True,
        }

    def rotate_to(self, angle_deg: float, timeout: float | None = None) -> float:
        with self._lock:
            if not self._open:
                raise DeviceError(self.name, "turntable is not open")
            delta = (angle_deg - self.angle()) % 360.0  # the table turns one way
            if delta < 1e-9:
                return self.angle()
            run_s = delta / self.speed_dps * self.options.time_scale
            total = run_s + self.options.settle_s * self.options.time_scale
            if timeout is not None and total > timeout:
                raise DeviceTimeout(
                    self.name,
                    f"a {delta:.1f} deg turn takes {total:.1f} s, over the "
                    f"{timeout:.1f} s timeout; nothing was sent",
                )
            self._abort.clear()
            t_on = self._start()
            try:
                aborted = self._abort.wait(max(0.0, run_s - (time.monotonic() - t_on)))
            finally:
                try:
                    t_off = self._send(self.options.codes.stop, retries=self.options.stop_retries)
                    self.rotating = False
                except DeviceError as exc:
                    raise MotionFault(self.name, f"could not stop the turntable: {exc}") from exc
            # what the table really turned is the time between the two commands, late or not
            turned = (t_off - t_on) / self.options.time_scale * self.speed_dps
            self.commanded += turned
            self.variance += (turned * self.options.speed_uncertainty) ** 2 + (
                self.options.timing_jitter_s * self.speed_dps
            ) ** 2
            self.moves += 1
            if aborted:
                raise MotionFault(self.name, f"rotation stopped at about {self.angle():.1f} deg")
            self._abort.wait(self.options.settle_s * self.options.time_scale)
            return self.angle()

    def home(self, timeout: float | None = None) -> None:
        """Open loop: turn to the commanded 0 deg (uncertainty is kept; ``zero()`` after aligning resets it)."""
        if self.angle() > 1e-6:
            self.rotate_to(0.0, timeout)

    def zero(self) -> None:
        """The table's mark is at 0 deg (aligned by eye or by a sensor): forget the accumulated error."""
        self.commanded = 0.0
        self.variance = 0.0

    def calibrate_full_turn(
        self, wait_for_mark: Callable[[float], float | None], timeout: float = 120.0
    ) -> float:
        """Time a full turn between two passes of the 0-degree mark; sets and returns ``speed_dps``.

        ``wait_for_mark(timeout)`` blocks until the mark passes its sensor (or an operator presses a key)
        and returns ``time.monotonic()`` of that moment, or None on timeout.
        """
        with self._lock:
            if not self._open:
                raise DeviceError(self.name, "turntable is not open")
            self._start()
            try:
                first = wait_for_mark(timeout)
                second = wait_for_mark(timeout) if first is not None else None
            finally:
                self._send(self.options.codes.stop, retries=self.options.stop_retries)
                self.rotating = False
            if first is None or second is None:
                raise DeviceTimeout(self.name, f"the mark did not pass twice within {timeout:.0f} s")
            period = (second - first) / self.options.time_scale
            self.speed_dps = 360.0 / period
            self.zero()  # the table stopped just past the mark
            return self.speed_dps

    # -- commands registered for the command layer ----------------------------------------------
    def mark(self) -> None:
        """The operator saw the table's mark pass its pointer (during ``calibrate``)."""
        try:
            self._marks.put_nowait(time.monotonic())
        except queue.Full:
            pass  # nobody is calibrating; the presses are not kept

    def _wait_for_mark(self, timeout: float) -> float | None:
        try:
            return self._marks.get(timeout=timeout)
        except queue.Empty:
            return None

    def calibrate(self, timeout_s: float = 120.0) -> dict[str, float]:
        """Full-turn calibration by hand: the table turns; press ``mark`` twice as the mark passes."""
        while not self._marks.empty():
            self._marks.get_nowait()
        speed = self.calibrate_full_turn(self._wait_for_mark, timeout=timeout_s)
        return {"speed_dps": round(speed, 4)}

    def commands(self) -> list[CommandSpec]:
        return [
            CommandSpec(
                "calibrate",
                "Time a full turn: the table turns; send mark each time its mark passes the pointer (twice)",
                lambda a: self.calibrate(a.timeout_s),
                args=CalibrateArgs,
            ),
            CommandSpec(
                "mark", "The mark passed the pointer (during calibrate)", lambda a: self.mark(), moves=False
            ),
        ]

    # -- reports ------------------------------------------------------------------------------
    def probe(self) -> dict[str, Any]:
        return {
            "device": self.name,
            "kind": self.kind,
            "port": self.options.port,
            "firmware": None,
            "state": ("rotating" if self.rotating else "stopped") if self._open else "closed",
            "angle_deg": round(self.angle(), 3),
            "uncertainty_deg": round(self.uncertainty_deg(), 3),
            "speed_dps": self.speed_dps,
        }

    def health(self) -> dict[str, Any]:
        return {
            "ok": self._open and self.link.is_open,
            "moves": self.moves,
            "acks": self.acks,
            "uncertainty_deg": round(self.uncertainty_deg(), 3),
        }
