"""Small in-process devices for engine tests: they record what the engine asked of them."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from agent.drivers.base import CameraSettings, Frame, FrameSet, SafeStateMixin, Trigger
from agent.errors import DeviceTimeout, MotionFault
from tests.support import wait_for  # noqa: F401  (re-exported for the engine tests)


class FakeTurntable(SafeStateMixin):
    role = "turntable"

    def __init__(self, name: str = "turntable", move_s: float = 0.0, fault_at_move: int | None = None):
        self.name = name
        self.move_s = move_s
        self.fault_at_move = fault_at_move
        self.angle_deg = 0.0
        self.moves: list[float] = []
        self.stops = 0
        self.homes = 0
        self._stop = threading.Event()

    def open(self) -> None: ...
    def close(self) -> None: ...
    def probe(self) -> dict[str, Any]:
        return {}

    def health(self) -> dict[str, Any]:
        return {"ok": True}

    def _safe(self) -> None:
        self.stop()

    def stop(self) -> None:
        self.stops += 1
        self._stop.set()

    def angle(self) -> float:
        return self.angle_deg

    def pose(self) -> dict[str, Any]:
        return {"turntable_deg": self.angle_deg, "turntable_uncertainty_deg": 0.0}

    def home(self, timeout: float | None = None) -> None:
        self.homes += 1
        self.angle_deg = 0.0

    def rotate_to(self, angle_deg: float, timeout: float | None = None) -> float:
        if self.fault_at_move is not None and len(self.moves) >= self.fault_at_move:
            raise MotionFault(self.name, "ALARM:1 hard limit triggered", code=1)
        self._stop.clear()
        if self.move_s and self._stop.wait(self.move_s):
            raise MotionFault(self.name, "stopped during the move")
        self.angle_deg = angle_deg
        self.moves.append(angle_deg)
        return angle_deg


class FakeCamera(SafeStateMixin):
    role = "camera"
    streams = ("color",)

    def __init__(self, name: str = "cam0", grab_s: float = 0.0, fail_grabs: set[int] | None = None):
        self.name = name
        self.grab_s = grab_s
        self.fail_grabs = fail_grabs or set()
        self.grabs = 0
        self.triggers: list[str] = []
        self._settings = CameraSettings(exposure_us=1000.0, gain=1.0, white_balance_k=5500)
        self.image = np.zeros((8, 12, 3), np.uint8)

    def open(self) -> None: ...
    def close(self) -> None: ...
    def probe(self) -> dict[str, Any]:
        return {}

    def health(self) -> dict[str, Any]:
        return {"ok": True}

    def settings(self) -> CameraSettings:
        return CameraSettings(**self._settings.__dict__)

    def configure(self, settings: CameraSettings) -> CameraSettings:
        self._settings = self._settings.merged(settings)
        return self.settings()

    def grab(self, trigger: Trigger, timeout: float) -> FrameSet:
        self.grabs += 1
        if self.grabs in self.fail_grabs:
            raise DeviceTimeout(self.name, "no frame (injected)")
        if self.grab_s:
            time.sleep(self.grab_s)
        self.triggers.append(trigger.trigger_id)
        frame = Frame(stream="color", image=self.image, capture_ns=time.time_ns(), sequence=self.grabs)
        return FrameSet(
            camera=self.name,
            trigger_id=trigger.trigger_id,
            frames={"color": frame},
            settings=self._settings.to_dict(),
        )


class FakeStrobe(SafeStateMixin):
    role = "strobe"

    def __init__(self, name: str = "strobe"):
        self.name = name
        self.lit = False
        self.pulses: list[tuple[str, float]] = []
        self.offs = 0

    def open(self) -> None: ...
    def close(self) -> None: ...
    def probe(self) -> dict[str, Any]:
        return {}

    def health(self) -> dict[str, Any]:
        return {"ok": True, "lit": self.lit}

    def _safe(self) -> None:
        self.off()

    def off(self) -> None:
        self.offs += 1
        self.lit = False

    def fire(
        self, trigger: Trigger, pulse_us: float, delay_us: float = 0.0, timeout: float | None = None
    ) -> dict[str, Any]:
        self.lit = True  # a driver that latches until told off: safe() must turn it off
        self.pulses.append((trigger.trigger_id, pulse_us))
        return {"trigger_id": trigger.trigger_id, "pulse_us": pulse_us}


class RecordingSink:
    """Stands in for the publisher: records frame identities; can be gated to hold the engine."""

    def __init__(self, spool: Any = None, block_after: int | None = None):
        self.block_after = block_after
        self.calls = 0
        self.frames: list[str] = []
        self.spool = spool
        self.gate = threading.Event()
        self.gate.set()

    def __call__(self, run: Any, step: Any, frameset: FrameSet, pose: dict[str, Any]) -> int:
        self.calls += 1
        if self.block_after is None or self.calls > self.block_after:
            self.gate.wait(10)
        n = 0
        for stream in frameset.frames:
            fid = f"{run.run_id}:{step.index}:{frameset.camera}:{stream}"
            if self.spool is not None:
                meta = {
                    "frame_id": fid,
                    "run_id": run.run_id,
                    "step": step.index,
                    "camera": frameset.camera,
                    "stream": stream,
                }
                if self.spool.put(meta, b"x" * 1000):
                    self.frames.append(fid)
            else:
                self.frames.append(fid)
            n += 1
        return n
