"""The run engine: executes a plan's steps with explicit run states.

States and legal transitions (every transition is published as an event)::

    idle -> running -> (pausing -> paused -> running)* -> completed
                    \\-> aborting -> aborted          (abort is immediate)
                    \\-> faulted                      (a device fault; the rig is made safe)

Pause is deferred to the next checkpoint (a settled, completed step). Each step: move -> wait until
arrived -> settle -> trigger (strobe) -> grab -> hand to the sink (spool + bus) -> verify.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import structlog

from agent.capture.plans import Step
from agent.drivers.base import FrameSet, Trigger
from agent.errors import (
    DeviceError,
    DeviceTimeout,
    PhenoRigError,
    RunStateError,
)

log = structlog.get_logger("phenorig.engine")


class RunState(str, Enum):
    IDLE = "idle"
    RUNNING = "running"
    PAUSING = "pausing"
    PAUSED = "paused"
    ABORTING = "aborting"
    ABORTED = "aborted"
    COMPLETED = "completed"
    FAULTED = "faulted"


TRANSITIONS: dict[RunState, set[RunState]] = {
    RunState.IDLE: {RunState.RUNNING},
    RunState.RUNNING: {RunState.PAUSING, RunState.ABORTING, RunState.COMPLETED, RunState.FAULTED},
    RunState.PAUSING: {RunState.PAUSED, RunState.RUNNING, RunState.ABORTING, RunState.FAULTED,
                       RunState.COMPLETED},
    RunState.PAUSED: {RunState.RUNNING, RunState.ABORTING},
    RunState.ABORTING: {RunState.ABORTED},
    RunState.ABORTED: set(),
    RunState.COMPLETED: set(),
    RunState.FAULTED: set(),
}
FINAL = {RunState.ABORTED, RunState.COMPLETED, RunState.FAULTED}


class AbortRequested(PhenoRigError):
    pass


@dataclass
class Run:
    run_id: str
    plan_name: str
    plan: Any
    steps: list[Step]
    expected_frames: int
    state: RunState = RunState.IDLE
    started_ns: int = 0
    ended_ns: int | None = None
    next_step: int = 0
    frames_sent: int = 0
    error: str | None = None
    error_device: str | None = None
    step_times: list[float] = field(default_factory=list)

    def progress(self) -> dict[str, Any]:
        n = len(self.steps)
        elapsed = ((self.ended_ns or time.time_ns()) - self.started_ns) / 1e9 if self.started_ns else 0.0
        done = self.next_step
        remaining = (elapsed / done * (n - done)) if done else None
        return {"run_id": self.run_id, "plan": self.plan_name, "state": self.state.value, "step": done,
                "steps": n, "percent": round(100.0 * done / n, 1) if n else 100.0,
                "elapsed_s": round(elapsed, 3),
                "remaining_s": None if remaining is None else round(remaining, 3),
                "frames_sent": self.frames_sent, "expected_frames": self.expected_frames,
                "error": self.error, "error_device": self.error_device}

    def manifest(self) -> dict[str, Any]:
        return {"run_id": self.run_id, "plan_name": self.plan_name, "plan": self.plan.model_dump(mode="json"),
                "steps": [s.to_dict() for s in self.steps], "expected_frames": self.expected_frames}


def new_run_id(plan_name: str) -> str:
    return f"{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}-{plan_name}-{uuid.uuid4().hex[:6]}"


class RunEngine:
    """Runs one plan at a time on a background thread."""

    def __init__(self, rig_id: str, devices: dict[str, Any],
                 sink: Callable[[Run, Step, FrameSet, dict[str, Any]], int],
                 on_event: Callable[[dict[str, Any]], None], grab_timeout_s: float = 10.0,
                 camera_retries: int = 2):
        self.rig_id = rig_id
        self.devices = devices
        self.sink = sink
        self.on_event = on_event
        self.grab_timeout_s = grab_timeout_s
        self.camera_retries = camera_retries
        self.run: Run | None = None
        self._thread: threading.Thread | None = None
        self._lock = threading.RLock()
        self._abort = threading.Event()
        self._resume = threading.Event()

    # -- commands -----------------------------------------------------------------------------
    def busy(self) -> bool:
        return self.run is not None and self.run.state not in FINAL

    def start(self, plan_name: str, plan: Any) -> Run:
        with self._lock:
            if self.busy():
                raise RunStateError(f"run {self.run.run_id} is {self.run.state.value}; abort it first")
            steps = plan.steps()
            expected = sum(len(self.devices[c].streams) for s in steps for c in s.cameras)
            run = Run(run_id=new_run_id(plan_name), plan_name=plan_name, plan=plan, steps=steps,
                      expected_frames=expected)
            self.run = run
            self._abort.clear()
            self._resume.clear()
            self._transition(run, RunState.RUNNING, manifest=run.manifest())
            run.started_ns = time.time_ns()
            self._thread = threading.Thread(target=self._execute, args=(run,), name=f"run-{run.run_id}",
                                            daemon=True)
            self._thread.start()
            return run

    def pause(self) -> dict[str, Any]:
        with self._lock:
            run = self._require_run()
            if run.state != RunState.RUNNING:
                raise RunStateError(f"cannot pause a run that is {run.state.value}")
            self._transition(run, RunState.PAUSING)
            return run.progress()

    def resume(self) -> dict[str, Any]:
        with self._lock:
            run = self._require_run()
            if run.state == RunState.PAUSING:
                self._transition(run, RunState.RUNNING)
            elif run.state == RunState.PAUSED:
                self._transition(run, RunState.RUNNING)
                self._resume.set()
            else:
                raise RunStateError(f"cannot resume a run that is {run.state.value}")
            return run.progress()

    def abort(self, reason: str = "abort requested") -> dict[str, Any]:
        with self._lock:
            run = self._require_run()
            if run.state in FINAL or run.state == RunState.ABORTING:
                raise RunStateError(f"cannot abort a run that is {run.state.value}")
            run.error = reason
            self._transition(run, RunState.ABORTING, reason=reason)
            self._abort.set()
            self._resume.set()
        self._stop_motion()
        return run.progress()

    def wait(self, timeout: float | None = None) -> Run | None:
        t = self._thread
        if t is not None:
            t.join(timeout)
        return self.run

    def status(self) -> dict[str, Any] | None:
        return self.run.progress() if self.run else None

    # -- internals ----------------------------------------------------------------------------
    def _require_run(self) -> Run:
        if self.run is None:
            raise RunStateError("no run has been started")
        return self.run

    def _transition(self, run: Run, new: RunState, **extra: Any) -> None:
        if new not in TRANSITIONS[run.state]:
            raise RunStateError(f"illegal transition {run.state.value} -> {new.value}")
        old, run.state = run.state, new
        if new in FINAL:
            run.ended_ns = time.time_ns()
        event = {"type": "state", "rig": self.rig_id, "run_id": run.run_id, "plan": run.plan_name,
                 "from": old.value, "to": new.value, "time_ns": time.time_ns(), "progress": run.progress(),
                 **extra}
        log.info("run state", run_id=run.run_id, old=old.value, new=new.value)
        try:
            self.on_event(event)
        except Exception:
            log.exception("event publication failed", run_id=run.run_id)

    def _stop_motion(self) -> None:
        for dev in self.devices.values():
            if getattr(dev, "role", None) in ("turntable", "stage"):
                try:
                    dev.stop()
                except Exception:
                    log.exception("stop failed", device=dev.name)

    def _safe_all(self) -> None:
        for dev in self.devices.values():
            dev.safe()  # never raises

    def _checkpoint(self, run: Run) -> None:
        """A settled point: honour a deferred pause, then an abort."""
        if self._abort.is_set():
            raise AbortRequested("aborted")
        with self._lock:
            if run.state == RunState.PAUSING:
                self._transition(run, RunState.PAUSED, progress_step=run.next_step)
                self._resume.clear()
        while run.state == RunState.PAUSED:
            self._resume.wait(0.5)
        if self._abort.is_set():
            raise AbortRequested("aborted")

    def _wait(self, seconds: float) -> None:
        if self._abort.wait(seconds):
            raise AbortRequested("aborted")

    def _execute(self, run: Run) -> None:
        structlog.contextvars.bind_contextvars(rig=self.rig_id, run_id=run.run_id)
        try:
            for step in run.steps[run.next_step:]:
                self._checkpoint(run)
                structlog.contextvars.bind_contextvars(step=step.index)
                t0 = time.monotonic()
                self._do_step(run, step)
                run.step_times.append(time.monotonic() - t0)
                run.next_step = step.index + 1
                self.on_event({"type": "step", "rig": self.rig_id, "run_id": run.run_id,
                               "step": step.index, "time_ns": time.time_ns(), "progress": run.progress()})
            self._finish_motion(run)
            with self._lock:
                self._transition(run, RunState.COMPLETED)
        except AbortRequested:
            self._safe_all()
            with self._lock:
                self._transition(run, RunState.ABORTED, reason=run.error)
        except DeviceError as exc:
            self._safe_all()
            run.error, run.error_device = str(exc), exc.device
            log.error("run faulted", device=exc.device, error=str(exc))
            with self._lock:
                if run.state == RunState.ABORTING:
                    self._transition(run, RunState.ABORTED, reason=run.error)
                else:
                    self._transition(run, RunState.FAULTED, device=exc.device, error=str(exc))
        except Exception as exc:  # a bug: still leave the rig safe and say so
            self._safe_all()
            run.error = f"{type(exc).__name__}: {exc}"
            log.exception("run failed")
            with self._lock:
                if run.state != RunState.ABORTING:
                    self._transition(run, RunState.FAULTED, error=run.error)
                else:
                    self._transition(run, RunState.ABORTED, reason=run.error)
        finally:
            structlog.contextvars.unbind_contextvars("step", "run_id")

    def _pose(self) -> dict[str, Any]:
        pose: dict[str, Any] = {}
        for dev in self.devices.values():
            if getattr(dev, "role", None) in ("turntable", "stage"):
                pose.update(dev.pose())
        return pose

    def _move(self, step: Step) -> None:
        if not step.motion:
            return
        motion = dict(step.motion)
        dev = self.devices[motion.pop("device")]
        if dev.role == "turntable":
            dev.rotate_to(motion["angle_deg"])
        else:
            dev.move_to(motion.get("x"), motion.get("y"), motion.get("z"), motion.get("feed_mm_min"))

    def _finish_motion(self, run: Run) -> None:
        if getattr(run.plan, "return_home", False):
            name = getattr(run.plan, "turntable", None) or getattr(run.plan, "gantry", None)
            if name:
                self.devices[name].home()

    def _do_step(self, run: Run, step: Step) -> None:
        self._move(step)
        self._wait(step.settle_s)
        pose = self._pose()
        trigger = Trigger(trigger_id=f"{run.run_id}:{step.index}", requested_ns=time.time_ns())
        if step.strobe:
            exposure = max((self.devices[c].settings().exposure_us or 1000.0) for c in step.cameras)
            self.devices[step.strobe].fire(trigger, pulse_us=exposure)
        for cam_name in step.cameras:
            frameset = self._grab_with_retries(self.devices[cam_name], trigger)
            run.frames_sent += self.sink(run, step, frameset, pose)

    def _grab_with_retries(self, camera: Any, trigger: Trigger) -> FrameSet:
        for attempt in range(self.camera_retries + 1):
            try:
                return camera.grab(trigger, timeout=self.grab_timeout_s)
            except DeviceTimeout as exc:  # transient: retry a bounded number of times
                log.warning("grab failed, retrying", device=camera.name, attempt=attempt + 1, error=str(exc))
                if attempt == self.camera_retries:
                    raise
                if self._abort.is_set():
                    raise AbortRequested("aborted") from None
        raise AssertionError("unreachable")
