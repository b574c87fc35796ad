"""Run an emulated board behind a pty pair, so a driver opens a real tty path (``/dev/pts/N``).

The board sees the pty master as its port; the driver opens ``bridge.path`` like any USB serial adapter
(no DTR reset there, so GRBL's driver has to soft-reset to get a banner, as on a real UART).
"""

from __future__ import annotations

import os
import select
import threading
import tty
from typing import Any

from agent.drivers.fake_firmware.base import get_board


class _MasterEnd:
    """What a board writes to: the master side of the pty."""

    def __init__(self, fd: int):
        self.fd = fd
        self.closed = False

    def deliver(self, data: bytes) -> None:
        if not self.closed:
            try:
                os.write(self.fd, data)
            except OSError:
                self.closed = True

    def lose(self) -> None:
        self.closed = True


class PtyBridge:
    """``with PtyBridge("grblsim", "g1", GrblBoard, time_scale="0.01") as bridge: open(bridge.path)``."""

    def __init__(self, scheme: str, name: str, board_class: type, **params: Any):
        self.board = get_board(scheme, name, {k: str(v) for k, v in params.items()}, board_class)
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # no echo, no CR/LF translation: bytes pass as on a UART
        self.path = os.ttyname(self.slave)
        self._end = _MasterEnd(self.master)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._pump, name=f"pty-{name}", daemon=True)

    def start(self) -> PtyBridge:
        self.board.attach(self._end)
        self._thread.start()
        return self

    def _pump(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.02)
            if not ready:
                continue
            try:
                data = os.read(self.master, 1024)
            except OSError:
                return
            if data:
                self.board.receive(data)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.board.detach(self._end)
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> PtyBridge:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
