"""A serial IR transmitter module (the common USB-TTL kind) and the IR-remote turntable it drives.

The module takes 5-byte frames ``A1 F1 <addr hi> <addr lo> <cmd>`` at 9600 baud, sends the NEC frame and
answers ``F1``. The turntable obeys the remote's codes for its address: start, stop, reverse, and speed
levels; its true angle integrates over (scaled) time, so a test can compare it with the driver's
open-loop estimate. ``irsim://<name>?addr=0x00FF&speeds=6,12,24&time_scale=0.01``.
"""

from __future__ import annotations

import time

from agent.drivers.fake_firmware.base import Board, SimPort

ACK = 0xF1
DEFAULT_CODES = {"start": 0x45, "stop": 0x46, "reverse": 0x47, "speed1": 0x0C, "speed2": 0x18, "speed3": 0x5E}


class IrTurntableBoard(Board):
    line_end = b""

    def __init__(self, name: str, params: dict[str, str]):
        super().__init__(name, params)
        self.address = int(params.get("addr", "0x00FF"), 0)
        self.speeds = [float(v) for v in params.get("speeds", "6,12,24").split(",")]  # deg/s per level
        self.codes = {k: int(params.get(k, hex(v)), 0) for k, v in DEFAULT_CODES.items()}
        self.rx = bytearray()
        self.frames: list[bytes] = []
        self.angle = 0.0  # true table angle, degrees (unwrapped)
        self.running = False
        self.direction = 1
        self.level = 0
        self._since = self.now()

    def _integrate(self) -> None:
        t = self.now()
        if self.running:
            self.angle += self.direction * self.speeds[self.level] * (t - self._since)
        self._since = t

    def true_angle(self) -> float:
        with self.lock:
            self._integrate()
            return self.angle

    def power_off(self) -> None:
        self._integrate()
        self.running = False  # the table keeps its own power, but the module is gone; stop for safety

    def receive(self, data: bytes) -> None:
        with self.lock:
            self.rx_log.append(data)
            self.rx += data
            while len(self.rx) >= 5:
                start = self.rx.find(b"\xa1\xf1")
                if start < 0:
                    self.rx.clear()
                    return
                del self.rx[:start]
                if len(self.rx) < 5:
                    return
                frame = bytes(self.rx[:5])
                del self.rx[:5]
                self.frames.append(frame)
                self._ir(frame[2] << 8 | frame[3], frame[4])
                self.send_line(bytes([ACK]))

    def _ir(self, address: int, command: int) -> None:
        if address != self.address:
            return  # another device's code: the table ignores it (the module still acknowledges)
        self._integrate()
        if command == self.codes["start"]:
            self.running = True
        elif command == self.codes["stop"]:
            self.running = False
        elif command == self.codes["reverse"]:
            self.direction = -self.direction
        else:
            for i in range(len(self.speeds)):
                if command == self.codes.get(f"speed{i + 1}"):
                    self.level = i

    def _apply_faults(self, data: bytes) -> bytes:
        f = self.faults
        if f.drop_bytes > 0:
            f.drop_bytes -= 1
            return b""
        if f.garble_lines > 0:
            f.garble_lines -= 1
            return bytes([data[0] ^ 0x5A])
        if f.partial_lines > 0:
            f.partial_lines -= 1
            return b""
        return data


class Serial(SimPort):
    scheme = "irsim"
    board_class = IrTurntableBoard


def wait_for_mark(board: IrTurntableBoard, timeout: float) -> float | None:
    """The table's 0-degree mark passing a fixed sensor: the monotonic time of the next crossing."""
    end = time.monotonic() + timeout
    last = board.true_angle()
    while time.monotonic() < end:
        time.sleep(0.0005)
        now_angle = board.true_angle()
        if int(now_angle // 360) != int(last // 360):
            return time.monotonic()
        last = now_angle
    return None
