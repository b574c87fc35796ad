"""A run as the engine keeps it: its states and legal transitions, its progress and manifest, and
the timings of its steps (``agent.capture.engine`` runs it)."""

from __future__ import annotations

import statistics
import time
import uuid
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from agent.capture.plan_kinds import FrameAcceptor, PlanKind
from agent.capture.plans import Step, steps_digest
from agent.drivers.base import FrameSet


class RunState(StrEnum):
    IDLE = "idle"
    RUNNING = "running"
    PAUSING = "pausing"
    PAUSED = "paused"
    ABORTING = "aborting"
    ABORTED = "aborted"
    COMPLETED = "completed"
    FAULTED = "faulted"


TRANSITIONS: dict[RunState, set[RunState]] = {
    RunState.IDLE: {RunState.RUNNING, RunState.PAUSED},
    RunState.RUNNING: {
        RunState.PAUSING,
        RunState.PAUSED,
        RunState.ABORTING,
        RunState.COMPLETED,
        RunState.FAULTED,
    },
    RunState.PAUSING: {
        RunState.PAUSED,
        RunState.RUNNING,
        RunState.ABORTING,
        RunState.FAULTED,
        RunState.COMPLETED,
    },
    RunState.PAUSED: {RunState.RUNNING, RunState.ABORTING, RunState.FAULTED},
    RunState.ABORTING: {RunState.ABORTED},
    RunState.ABORTED: set(),
    RunState.COMPLETED: set(),
    RunState.FAULTED: set(),
}
FINAL = {RunState.ABORTED, RunState.COMPLETED, RunState.FAULTED}


@dataclass
class StepTiming:
    move_s: float = 0.0
    settle_s: float = 0.0
    pace_s: float = 0.0
    grab_s: float = 0.0
    deliver_s: float = 0.0
    journal_s: float = 0.0
    total_s: float = 0.0

    @property
    def overhead_s(self) -> float:
        """Engine time beyond moving, settling, pacing and the camera's own grab."""
        return self.total_s - self.move_s - self.settle_s - self.pace_s - self.grab_s


@dataclass
class _Delivery:
    """A captured step on its way to the spool and the bus."""

    step: Step
    framesets: list[FrameSet]
    pose: dict[str, Any]
    timing: StepTiming
    future: Future | None = None
    note: dict[str, Any] | None = None  # what the plan's acceptor said about it (for the step event)


@dataclass
class Run:
    run_id: str
    plan_name: str
    plan: PlanKind
    steps: list[Step]
    expected_frames: int
    state: RunState = RunState.IDLE
    started_ns: int = 0
    ended_ns: int | None = None
    next_step: int = 0
    frames_sent: int = 0
    error: str | None = None
    error_device: str | None = None
    step_times: deque[float] = field(default_factory=lambda: deque(maxlen=200))
    timings: deque[StepTiming] = field(default_factory=lambda: deque(maxlen=10_000))
    suspended_by: str | None = None
    user_paused: bool = False
    interrupted: bool = False
    restored_from_step: int | None = None
    created_ns: int = field(default_factory=time.time_ns)
    pace_origin: float | None = None  # monotonic time that step at_s = 0 corresponds to
    acceptor: FrameAcceptor | None = None  # the plan's judge of frame sets (calibration), fresh per run
    feedback: str | None = None  # the acceptor's last word on the step under way (status)

    def progress(self) -> dict[str, Any]:
        n = len(self.steps)
        elapsed = ((self.ended_ns or time.time_ns()) - self.started_ns) / 1e9 if self.started_ns else 0.0
        done = self.next_step
        remaining = None
        if self.state in FINAL:
            remaining = 0.0
        elif self.step_times:
            remaining = statistics.median(self.step_times) * (n - done)
        return {
            "run_id": self.run_id,
            "plan": self.plan_name,
            "state": self.state.value,
            "step": done,
            "steps": n,
            "percent": round(100.0 * done / n, 1) if n else 100.0,
            "elapsed_s": round(elapsed, 3),
            "remaining_s": None if remaining is None else round(remaining, 3),
            "frames_sent": self.frames_sent,
            "expected_frames": self.expected_frames,
            "suspended_by": self.suspended_by,
            "restored_from_step": self.restored_from_step,
            "error": self.error,
            "error_device": self.error_device,
            **({"feedback": self.feedback} if self.feedback else {}),
        }

    def manifest(self) -> dict[str, Any]:
        return {
            "run_id": self.run_id,
            "plan_name": self.plan_name,
            "plan": self.plan.model_dump(mode="json"),
            "steps": [s.to_dict() for s in self.steps],
            "expected_frames": self.expected_frames,
            "created_ns": self.created_ns,
        }

    def timing_summary(self) -> dict[str, float] | None:
        """Medians over the run's steps (seconds): what the bench reports."""
        if not self.timings:
            return None
        ts = list(self.timings)
        out = {
            k: statistics.median(getattr(t, k) for t in ts)
            for k in ("move_s", "settle_s", "pace_s", "grab_s", "deliver_s", "journal_s", "total_s")
        }
        out["overhead_s"] = statistics.median(t.overhead_s for t in ts)
        return out

    def journal_manifest(self) -> dict[str, Any]:
        """The manifest without the step list (recomputed from the plan on resume, checked by digest)."""
        m = self.manifest()
        m.pop("steps")
        m["step_count"] = len(self.steps)
        m["steps_digest"] = steps_digest(self.steps)
        return m


def new_run_id(plan_name: str) -> str:
    return f"{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}-{plan_name}-{uuid.uuid4().hex[:6]}"
