"""The run engine: executes a plan's steps with explicit run states.

States and legal transitions (every transition is published as an event and journaled)::

    idle -> running -> (pausing -> paused -> running)* -> completed
                    \\-> aborting -> aborted          (abort is immediate)
                    \\-> faulted                      (a device fault; the rig is made safe)
    running -> paused                                 (a suspender holds, or the agent shuts down)
    idle -> paused                                    (a journaled run restored in its paused state)

Pause is deferred to the next checkpoint (before a step, when the previous one has settled and been
delivered). Suspenders (spool full, host unreachable, a device reconnecting) pause the run while their
condition holds and resume it when it clears. A shutdown interrupts the run (journaled as paused and
interrupted) so it resumes after the restart instead of being lost.

Each step: move -> wait until arrived -> settle -> trigger (strobe) -> grab -> hand to the sink (spool +
bus) -> journal. The hand-over is pipelined: step k is spooled and published on a delivery thread while
step k+1 moves and settles, and journaled once it is in the spool. Camera timeouts are retried a
bounded number of times per step; motion faults fail fast. On fault, abort and shutdown every device is
made safe (strobes off, motion stopped).
"""

from __future__ import annotations

import contextvars
import statistics
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Protocol

import structlog

from agent.capture import plant_identity
from agent.capture.journal import Journal, JournaledRun, RunJournal
from agent.capture.plans import Step, plan_from_dict, steps_digest
from agent.drivers.base import FrameSet, Trigger
from agent.errors import (
    DeviceDisconnected,
    DeviceError,
    DeviceTimeout,
    PhenoRigError,
    PlanError,
    ProtocolError,
    RunStateError,
    SpoolFull,
    StorageError,
)

log = structlog.get_logger("phenorig.engine")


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
# a vanished camera is transient too: its next grab reopens it by hardware id (never mixing frames
# of two connections in one frame set)
TRANSIENT_CAMERA_ERRORS = (DeviceTimeout, ProtocolError, DeviceDisconnected)


class AbortRequested(PhenoRigError):
    pass


class Suspender(Protocol):
    """A condition that holds a run: ``check()`` returns why the run must wait, or None."""

    name: str

    def check(self) -> str | None: ...


class ConditionSuspender:
    """A suspender from a function returning a reason (or None)."""

    def __init__(self, name: str, condition: Callable[[], str | None]):
        self.name = name
        self.condition = condition

    def check(self) -> str | None:
        try:
            return self.condition()
        except Exception as exc:  # a broken check must not kill the run; say so and hold it
            return f"{self.name} check failed: {exc}"


class SpoolSuspender:
    """Holds the run while the spool has no room for another frame (after a ``SpoolFull``)."""

    name = "spool"

    def __init__(self, spool: Any):
        self.spool = spool
        self.needed = 0

    def note_full(self, needed: int) -> None:
        self.needed = max(self.needed, int(needed))

    def check(self) -> str | None:
        need = max(self.needed, self.spool.largest_entry)
        if need and not self.spool.has_room(need):
            return (
                f"spool full ({self.spool.used_bytes / 1e6:.2f} of {self.spool.max_bytes / 1e6:.2f} MB); "
                f"waiting for host acknowledgements"
            )
        self.needed = 0
        return None


class PaceSuspender:
    """Holds a paced run (stream, burst) that falls behind its rate.

    The engine never skips a step to catch up, so a board whose card cannot absorb the stream would
    otherwise just capture slower than asked, silently. Past ``max_lag_s`` behind schedule the run is
    suspended for ``hold_s`` with the reason (how late, how long delivery takes against the period), and
    then goes on at its rate from where it is: every frame kept, and the shortfall visible in the events
    and status. ``bench/codec_bench.py`` says which encodings let a rate fit a card.
    """

    name = "pace"

    def __init__(self, max_lag_s: float = 1.0, hold_s: float = 2.0):
        self.max_lag_s = max_lag_s
        self.hold_s = hold_s
        self._reason: str | None = None
        self._until = 0.0

    def note_lag(self, run: Run, step: Step, lag_s: float) -> None:
        recent = list(run.timings)[-10:]
        deliver = sum(t.deliver_s for t in recent) / len(recent) if recent else 0.0
        grab = sum(t.grab_s for t in recent) / len(recent) if recent else 0.0
        step_s = sum(t.total_s for t in recent) / len(recent) if recent else 0.0
        period = step.at_s / step.index if step.index else 0.0
        if deliver > period:
            why = f"delivering a step takes {deliver * 1e3:.0f} ms: the spool cannot keep up"
        elif grab > period:
            why = f"grabbing a frame set takes {grab * 1e3:.0f} ms: the camera cannot keep up"
        else:
            why = f"a step takes {step_s * 1e3:.0f} ms"
        self._reason = (
            f"capture fell {lag_s:.1f} s behind its rate at step {step.index} "
            f"(period {period * 1e3:.0f} ms): {why}"
        )
        self._until = time.monotonic() + self.hold_s

    def check(self) -> str | None:
        if self._reason is not None and time.monotonic() < self._until:
            return self._reason
        self._reason = None
        return None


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
    step_times: deque[float] = field(default_factory=lambda: deque(maxlen=200))
    timings: deque[StepTiming] = field(default_factory=lambda: deque(maxlen=10_000))
    suspended_by: str | None = None
    user_paused: bool = False
    interrupted: bool = False
    restored_from_step: int | None = None
    created_ns: int = field(default_factory=time.time_ns)
    pace_origin: float | None = None  # monotonic time that step at_s = 0 corresponds to
    acceptor: Any = None  # the plan's judge of frame sets (calibration), fresh for every run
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

    def journal_manifest(self) -> dict[str, Any]:
        """The manifest without the step list (recomputed from the plan on resume, checked by digest)."""
        m = self.manifest()
        m.pop("steps")
        m["step_count"] = len(self.steps)
        m["steps_digest"] = steps_digest(self.steps)
        return m


def new_run_id(plan_name: str) -> str:
    return f"{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}-{plan_name}-{uuid.uuid4().hex[:6]}"


class RunEngine:
    """Runs one plan at a time on a background thread."""

    def __init__(
        self,
        rig_id: str,
        devices: dict[str, Any],
        sink: Callable[[Run, Step, FrameSet, dict[str, Any]], int],
        on_event: Callable[[dict[str, Any]], None],
        grab_timeout_s: float = 10.0,
        camera_retries: int = 2,
        journal: Journal | None = None,
        suspenders: list[Suspender] | None = None,
        poll_s: float = 0.05,
        pipeline: bool = True,
    ):
        self.rig_id = rig_id
        self.devices = devices
        self.sink = sink
        self.on_event = on_event
        self.grab_timeout_s = grab_timeout_s
        self.camera_retries = camera_retries
        self.journal = journal
        self.pace = PaceSuspender()  # always on: a paced run that falls behind says so
        self.suspenders: list[Suspender] = [*(suspenders or []), self.pace]
        self.poll_s = poll_s
        # deliver step k (encode, spool fsync, publish) while step k+1 moves and settles; the step is
        # journaled only once its frames are in the spool, so resuming is unchanged
        self.pipeline = pipeline
        self.run: Run | None = None
        self._run_journal: RunJournal | None = None
        self._thread: threading.Thread | None = None
        self._lock = threading.RLock()
        self._abort = threading.Event()
        self._interrupt = False
        self._wake = threading.Event()

    # -- commands -----------------------------------------------------------------------------
    def busy(self) -> bool:
        return self.run is not None and self.run.state not in FINAL

    def expected_frames(self, steps: list[Step]) -> int:
        return sum(len(self.devices[c].streams) for s in steps for c in s.cameras)

    def start(self, plan_name: str, plan: Any) -> Run:
        with self._lock:
            if self.busy():
                run = self.run
                if (
                    run.restored_from_step is not None
                    and run.plan_name == plan_name
                    and run.plan.model_dump(mode="json") == plan.model_dump(mode="json")
                ):
                    # the same plan as the interrupted run: carry that run on rather than start over
                    log.info(
                        "resuming the interrupted run of this plan instead of starting a new one",
                        run_id=run.run_id,
                    )
                    if run.state == RunState.PAUSED and run.user_paused:
                        self.resume()
                    return run
                raise RunStateError(f"run {run.run_id} is {run.state.value}; abort it first")
            steps = plan.steps()
            self._check_devices(steps)
            run = Run(
                run_id=new_run_id(plan_name),
                plan_name=plan_name,
                plan=plan,
                steps=steps,
                expected_frames=self.expected_frames(steps),
            )
            self._begin(run, RunState.RUNNING)
            return run

    def restore(self, journaled: JournaledRun, auto_resume: bool = True) -> Run | None:
        """Take over a run the journal says is unfinished (after a crash or a shutdown).

        Resumes from the step after the last completed one; a run that was paused by its user stays
        paused (as does every run when ``auto_resume`` is off) until ``resume``. A run that was being
        aborted is finished as aborted. Returns the run, or None if nothing is left to do."""
        m = journaled.manifest
        with self._lock:
            if self.busy():
                raise RunStateError(
                    f"run {self.run.run_id} is {self.run.state.value}; cannot restore another"
                )
            rj = self.journal.reopen(journaled.run_id) if self.journal else None
            if journaled.state == "aborting":
                if rj:
                    rj.state("aborted", reason="abort was under way when the agent stopped")
                    rj.close()
                return None
            try:
                plan = plan_from_dict(m["plan"])
                steps = plan.steps()
                if steps_digest(steps) != m.get("steps_digest"):
                    raise PlanError("the plan no longer expands to the journaled steps")
                self._check_devices(steps)
            except (PlanError, DeviceError, KeyError) as exc:
                if rj:
                    rj.state("faulted", error=f"cannot resume: {exc}")
                    rj.close()
                log.error("journaled run cannot be resumed", run_id=journaled.run_id, error=str(exc))
                return None
            run = Run(
                run_id=journaled.run_id,
                plan_name=m["plan_name"],
                plan=plan,
                steps=steps,
                expected_frames=m.get("expected_frames") or self.expected_frames(steps),
                next_step=journaled.next_step,
                frames_sent=journaled.frames,
                created_ns=m.get("created_ns", time.time_ns()),
            )
            run.restored_from_step = journaled.next_step
            run.suspended_by = journaled.suspended_by if journaled.paused_by == "suspender" else None
            if rj is not None and not journaled.interrupted:
                # no shutdown wrote it: the agent was killed or lost power; say so before going on
                rj.state(
                    journaled.state,
                    interrupted=True,
                    paused_by=journaled.paused_by,
                    suspended_by=journaled.suspended_by,
                    reason="the agent stopped without a clean shutdown (crash or power cut)",
                )
            run.user_paused = journaled.user_paused or not auto_resume
            self._run_journal = rj
            self._begin(run, RunState.PAUSED if run.user_paused else RunState.RUNNING, restored=True)
            return run

    def pause(self) -> dict[str, Any]:
        with self._lock:
            run = self._require_run()
            if run.state == RunState.PAUSED and run.suspended_by and not run.user_paused:
                run.user_paused = True  # stays paused after the suspension clears
                self._journal_pause(run)
                return run.progress()
            if run.state != RunState.RUNNING:
                raise RunStateError(f"cannot pause a run that is {run.state.value}")
            run.user_paused = True
            self._transition(run, RunState.PAUSING)
            return run.progress()

    def resume(self) -> dict[str, Any]:
        with self._lock:
            run = self._require_run()
            if run.state == RunState.PAUSING:
                run.user_paused = False
                self._transition(run, RunState.RUNNING)
            elif run.state == RunState.PAUSED:
                run.user_paused = False
                if not run.suspended_by:
                    self._transition(run, RunState.RUNNING)
                else:  # it carries on by itself once the suspender clears (after a restart too)
                    self._journal_pause(run)
                self._wake.set()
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
            self._wake.set()
        self._stop_motion()
        return run.progress()

    def interrupt(self, reason: str = "agent shutting down", timeout: float = 10.0) -> None:
        """Stop now, make the rig safe, keep the run resumable (journaled as paused, interrupted)."""
        with self._lock:
            if not self.busy() or self.run.state == RunState.ABORTING:
                return
            self._interrupt = True
            self.run.error = None
            self._abort.set()
            self._wake.set()
        self._stop_motion()
        self.wait(timeout)

    def wake(self) -> None:
        """Re-check the suspenders now (e.g. acknowledgements just freed spool room)."""
        self._wake.set()

    def wait(self, timeout: float | None = None) -> Run | None:
        t = self._thread
        if t is not None:
            t.join(timeout)
        return self.run

    def status(self) -> dict[str, Any] | None:
        return self.run.progress() if self.run else None

    def timing_summary(self) -> dict[str, float] | None:
        """Medians over the current run's steps (seconds): what the bench reports."""
        run = self.run
        if run is None or not run.timings:
            return None
        ts = list(run.timings)
        out = {
            k: statistics.median(getattr(t, k) for t in ts)
            for k in ("move_s", "settle_s", "pace_s", "grab_s", "deliver_s", "journal_s", "total_s")
        }
        out["overhead_s"] = statistics.median(t.overhead_s for t in ts)
        return out

    # -- internals ----------------------------------------------------------------------------
    def _check_devices(self, steps: list[Step]) -> None:
        names = {c for s in steps for c in s.cameras}
        for s in steps:
            names.update(m["device"] for m in (s.motion, s.aux_motion) if m)
            if s.strobe:
                names.add(s.strobe)
        missing = sorted(n for n in names if n not in self.devices)
        if missing:
            raise PlanError(f"the plan uses devices this rig does not have: {', '.join(missing)}")

    def _begin(self, run: Run, state: RunState, restored: bool = False) -> None:
        self.run = run
        self._abort.clear()
        self._wake.clear()
        self._interrupt = False
        if self.journal is not None and not restored:
            self._run_journal = self.journal.create(run.journal_manifest())
        elif self.journal is None:
            self._run_journal = None
        run.started_ns = time.time_ns()
        extra: dict[str, Any] = {"manifest": run.manifest()}
        if restored:
            extra["resumed_from_step"] = run.restored_from_step
        self._transition(run, state, **extra)
        self._thread = threading.Thread(
            target=self._execute, args=(run,), name=f"run-{run.run_id}", daemon=True
        )
        self._thread.start()

    def _require_run(self) -> Run:
        if self.run is None:
            raise RunStateError("no run has been started")
        return self.run

    @staticmethod
    def _paused_by(run: Run) -> str:
        if run.user_paused:
            return "user"
        return "suspender" if run.suspended_by else "shutdown"

    def _journal_pause(self, run: Run, **extra: Any) -> None:
        """A paused run whose holder changed (the user paused or resumed it while suspended)."""
        if self._run_journal is not None:
            self._run_journal.state(
                "paused", paused_by=self._paused_by(run), suspended_by=run.suspended_by, **extra
            )

    def _transition(self, run: Run, new: RunState, **extra: Any) -> None:
        if new not in TRANSITIONS[run.state]:
            raise RunStateError(f"illegal transition {run.state.value} -> {new.value}")
        old, run.state = run.state, new
        if new in FINAL:
            run.ended_ns = time.time_ns()
        if self._run_journal is not None:
            record = {
                k: v
                for k, v in extra.items()
                if k in ("reason", "error", "device", "suspended_by", "interrupted")
            }
            if new in (RunState.PAUSED, RunState.PAUSING):
                record["paused_by"] = "user" if new == RunState.PAUSING else self._paused_by(run)
                record.setdefault("suspended_by", run.suspended_by)
            self._run_journal.state(new.value, **record)
        event = {
            "type": "state",
            "rig": self.rig_id,
            "run_id": run.run_id,
            "plan": run.plan_name,
            "from": old.value,
            "to": new.value,
            "time_ns": time.time_ns(),
            "progress": run.progress(),
            **extra,
        }
        log.info(
            "run state",
            run_id=run.run_id,
            old=old.value,
            new=new.value,
            **{k: v for k, v in extra.items() if k in ("reason", "error", "device", "suspended_by")},
        )
        self._emit(event)

    def _emit(self, event: dict[str, Any]) -> None:
        try:
            self.on_event(event)
        except Exception:
            log.exception("event publication failed", run_id=event.get("run_id"))

    def _stop_motion(self) -> None:
        for dev in self.devices.values():
            if getattr(dev, "role", None) in ("turntable", "stage"):
                try:
                    dev.stop()
                except Exception:
                    log.exception("stop failed", device=dev.name)

    def _safe_all(self) -> None:
        for dev in self.devices.values():
            dev.safe()  # never raises: strobes off, motion stopped (feed hold)

    def _home_after_abort(self, run: Run) -> None:
        """The optional part of the safe state after a user's abort: home and/or park the gantry."""
        if getattr(run.plan, "home_on_abort", False):
            for name in self._motion_devices(run):
                try:
                    self.devices[name].home()
                except Exception as exc:
                    log.warning("homing after abort failed", device=name, error=str(exc))
        park = getattr(run.plan, "park_mm", None)
        if park is not None:
            try:
                self.devices[run.plan.gantry].move_to(*park)
                log.info("gantry parked after abort", device=run.plan.gantry, park_mm=list(park))
            except Exception as exc:
                log.warning("parking after abort failed", device=run.plan.gantry, error=str(exc))

    def _motion_devices(self, run: Run) -> list[str]:
        return [
            n
            for n in (
                getattr(run.plan, "turntable", None),
                getattr(run.plan, "gantry", None),
                getattr(run.plan, "tilt", None),
            )
            if n
        ]

    # -- checkpoints, suspension, pacing ------------------------------------------------------
    def _suspend_reason(self) -> str | None:
        for s in self.suspenders:
            reason = s.check()
            if reason:
                return reason
        return None

    def _raise_if_aborted(self) -> None:
        if self._abort.is_set():
            raise AbortRequested("interrupted" if self._interrupt else "aborted")

    def _hold(self, run: Run) -> None:
        """Wait in PAUSED while the user's pause or a suspender holds; then back to RUNNING."""
        while True:
            self._raise_if_aborted()
            with self._lock:
                if run.state != RunState.PAUSED:
                    return
                reason = self._suspend_reason()
                if reason != run.suspended_by:
                    if reason is None:
                        log.info("suspension cleared", run_id=run.run_id, was=run.suspended_by)
                        self._emit(
                            {
                                "type": "suspension",
                                "rig": self.rig_id,
                                "run_id": run.run_id,
                                "cleared": run.suspended_by,
                                "time_ns": time.time_ns(),
                            }
                        )
                    run.suspended_by = reason
                if reason is None and not run.user_paused:
                    self._transition(run, RunState.RUNNING, resumed_after="suspension")
                    run.pace_origin = None
                    return
            self._wake.wait(self.poll_s)
            self._wake.clear()

    def _suspend(self, run: Run, reason: str) -> None:
        with self._lock:
            run.suspended_by = reason
            if run.state in (RunState.RUNNING, RunState.PAUSING):
                self._transition(run, RunState.PAUSED, suspended_by=reason)
        self._hold(run)

    def _checkpoint(self, run: Run) -> None:
        """A settled point: honour an abort, a deferred pause, then the suspenders."""
        self._raise_if_aborted()
        with self._lock:
            if run.state == RunState.PAUSING:
                self._transition(run, RunState.PAUSED, progress_step=run.next_step)
        if run.state == RunState.PAUSED:
            self._hold(run)
            run.pace_origin = None
        reason = self._suspend_reason()
        if reason:
            self._suspend(run, reason)
        self._raise_if_aborted()

    def _wait(self, seconds: float) -> None:
        if seconds > 0 and self._abort.wait(seconds):
            self._raise_if_aborted()

    def _pace(self, run: Run, step: Step) -> float:
        """Paced plans (stream, burst): trigger at ``at_s`` after the run (or its resumption) began."""
        if step.at_s is None:
            return 0.0
        now = time.monotonic()
        origin = run.pace_origin
        if origin is None:
            run.pace_origin = now - step.at_s
            return 0.0
        delay = origin + step.at_s - now
        if delay > 0:
            self._wait(delay)
            return delay
        if -delay > self.pace.max_lag_s:
            self.pace.note_lag(run, step, -delay)
            self._suspend(run, self.pace.check() or "capture behind its rate")
            run.pace_origin = time.monotonic() - step.at_s  # on at the rate from here, nothing skipped
        return 0.0

    # -- the run ------------------------------------------------------------------------------
    def _execute(self, run: Run) -> None:
        structlog.contextvars.bind_contextvars(rig=self.rig_id, run_id=run.run_id)
        executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"deliver-{run.run_id}")
        inflight: list[_Delivery] = []  # at most one: the previous step, being spooled and published
        try:
            if run.state == RunState.PAUSED:
                self._hold(run)
            run.acceptor = run.plan.acceptor() if hasattr(run.plan, "acceptor") else None
            self._prepare_motion(run)
            index = run.next_step
            while index < len(run.steps):
                step = run.steps[index]
                t0 = time.monotonic()
                if inflight and (run.state == RunState.PAUSING or self._abort.is_set()):
                    self._complete(run, inflight.pop())  # pause and abort come after a delivered step
                self._checkpoint(run)
                structlog.contextvars.bind_contextvars(step=step.index)
                timing = StepTiming()
                timing.pace_s = self._pace(run, step)
                self._move_and_settle(step, timing)
                if inflight:  # the previous step's frames were written while this one moved and settled
                    self._complete(run, inflight.pop())
                delivery = self._capture_accepted(run, step, timing)
                delivery.future = executor.submit(
                    contextvars.copy_context().run, self._deliver_once, run, delivery
                )
                inflight.append(delivery)
                if not self.pipeline:
                    self._complete(run, inflight.pop())
                timing.total_s = time.monotonic() - t0
                run.timings.append(timing)
                run.step_times.append(timing.total_s)
                index += 1
            if inflight:
                t = time.monotonic()
                last = inflight[-1]
                self._complete(run, inflight.pop())
                last.timing.total_s += time.monotonic() - t
            self._raise_if_aborted()
            self._finish_motion(run)
            with self._lock:
                self._transition(run, RunState.COMPLETED)
        except AbortRequested:
            self._end_aborted(run, inflight)
        except (DeviceError, StorageError) as exc:
            if self._abort.is_set():  # the stop we sent made the move fail: that is the abort, not a fault
                log.info("device stopped by the abort", error=str(exc))
                self._end_aborted(run, inflight)
                return
            self._safe_all()
            self._drain(run, inflight)
            device = exc.device if isinstance(exc, DeviceError) else "storage"
            run.error, run.error_device = str(exc), device
            log.error("run faulted", device=device, error=str(exc))
            with self._lock:
                self._transition(run, RunState.FAULTED, device=device, error=str(exc))
        except Exception as exc:  # a bug: still leave the rig safe and say so
            self._safe_all()
            self._drain(run, inflight)
            run.error = f"{type(exc).__name__}: {exc}"
            log.exception("run failed")
            with self._lock:
                if run.state == RunState.ABORTING:
                    self._transition(run, RunState.ABORTED, reason=run.error)
                else:
                    self._transition(run, RunState.FAULTED, error=run.error)
        finally:
            executor.shutdown(wait=True)
            if run.state in FINAL and self._run_journal is not None:
                self._run_journal.close()
            structlog.contextvars.unbind_contextvars("step", "run_id")

    def _deliver_once(self, run: Run, delivery: _Delivery) -> int:
        """On the delivery thread: spool and publish a step's frame sets (SpoolFull is handled later,
        on the engine thread, where the run can be suspended)."""
        t = time.monotonic()
        try:
            return sum(self.sink(run, delivery.step, fs, delivery.pose) for fs in delivery.framesets)
        finally:
            delivery.timing.deliver_s = time.monotonic() - t

    def _complete(self, run: Run, delivery: _Delivery) -> None:
        """Wait for a step's delivery, then journal it: from here on the step is done."""
        try:
            frames = delivery.future.result()
        except SpoolFull:
            # again on this thread: suspends until acknowledgements free room; frames already
            # spooled are skipped by the sink, so nothing is written twice
            frames = sum(self._deliver(run, delivery.step, fs, delivery.pose) for fs in delivery.framesets)
        run.frames_sent += frames
        t = time.monotonic()
        if self._run_journal is not None:
            self._run_journal.step(delivery.step.index, frames)
        delivery.timing.journal_s = time.monotonic() - t
        run.next_step = delivery.step.index + 1
        self._emit(
            {
                "type": "step",
                "rig": self.rig_id,
                "run_id": run.run_id,
                "step": delivery.step.index,
                "label": delivery.step.label,
                "time_ns": time.time_ns(),
                "progress": run.progress(),
                **(delivery.note or {}),
            }
        )

    def _drain(self, run: Run, inflight: list[_Delivery]) -> None:
        """After an abort or a fault: finish the delivery under way, so captured frames are kept."""
        while inflight:
            try:
                self._complete(run, inflight.pop())
            except Exception as exc:
                log.warning("the last delivery did not finish", error=str(exc))

    def _end_aborted(self, run: Run, inflight: list[_Delivery]) -> None:
        self._safe_all()
        self._drain(run, inflight)
        with self._lock:
            if self._interrupt:
                self._interrupted(run)
            else:
                self._home_after_abort(run)
                self._transition(run, RunState.ABORTED, reason=run.error)

    def _interrupted(self, run: Run) -> None:
        run.interrupted = True
        if run.state in (RunState.RUNNING, RunState.PAUSING):
            # a pause the user asked for (pausing) is kept across the restart; otherwise it carries on
            self._transition(run, RunState.PAUSED, interrupted=True, reason="agent shutting down")
        else:  # already paused (suspended or by the user): keep who holds it, and that it stopped
            self._journal_pause(run, interrupted=True, reason="agent shutting down")
        if self._run_journal is not None:
            self._run_journal.close()
            self._run_journal = None

    def _pose(self) -> dict[str, Any]:
        pose: dict[str, Any] = {}
        for dev in self.devices.values():
            if getattr(dev, "role", None) in ("turntable", "stage"):
                pose.update(dev.pose())
        return pose

    def _move_one(self, motion: dict[str, Any]) -> None:
        motion = dict(motion)
        dev = self.devices[motion.pop("device")]
        if dev.role == "turntable":
            dev.rotate_to(motion["angle_deg"])
        else:
            dev.move_to(motion.get("x"), motion.get("y"), motion.get("z"), motion.get("feed_mm_min"))

    def _prepare_motion(self, run: Run) -> None:
        """Camera exposure from the plan; home first (always again after a restart: position is lost)."""
        exposure = getattr(run.plan, "exposure_us", None)
        if exposure:
            from agent.drivers.base import CameraSettings

            for cam in {c for s in run.steps for c in s.cameras}:
                self.devices[cam].configure(CameraSettings(exposure_us=exposure))
        if getattr(run.plan, "home_first", False) and run.next_step < len(run.steps):
            name = getattr(run.plan, "gantry", None)
            if name:
                self._raise_if_aborted()
                self.devices[name].home()

    def _finish_motion(self, run: Run) -> None:
        if getattr(run.plan, "return_home", False):
            for name in (getattr(run.plan, "turntable", None), getattr(run.plan, "gantry", None)):
                if name:
                    self.devices[name].home()

    def _move_and_settle(self, step: Step, timing: StepTiming) -> None:
        t = time.monotonic()
        for motion in (step.aux_motion, step.motion):
            if motion:
                self._move_one(motion)  # motion faults propagate at once: no retries
        timing.move_s = time.monotonic() - t
        t = time.monotonic()
        self._wait(step.settle_s)
        timing.settle_s = time.monotonic() - t
        self._raise_if_aborted()

    def _capture(self, run: Run, step: Step, timing: StepTiming) -> _Delivery:
        pose = self._pose()
        trigger = Trigger(trigger_id=f"{run.run_id}:{step.index}", requested_ns=time.time_ns())
        environment = self._environment()
        framesets = []
        t = time.monotonic()
        fire = None
        pulses: list[dict[str, Any]] = []
        if step.strobe:
            pulse_us, delay_us = self._strobe_pulse(run, step)

            def fire() -> None:
                pulses.append(self.devices[step.strobe].fire(trigger, pulse_us=pulse_us, delay_us=delay_us))

            fire()
        for cam_name in step.cameras:
            framesets.append(self._grab_with_retries(self.devices[cam_name], trigger, refire=fire))
        timing.grab_s = time.monotonic() - t
        for fs in framesets:
            if environment:
                fs.extra.setdefault("environment", environment)
            if pulses:  # the controller's own timestamps of the pulse(s) that lit this step
                fs.extra.setdefault("strobe", {"device": step.strobe, "pulses": pulses})
        return _Delivery(step=step, framesets=framesets, pose=pose, timing=timing)

    def _capture_accepted(self, run: Run, step: Step, timing: StepTiming) -> _Delivery:
        """Capture a step; with a plan's acceptor (calibration), grab again at the plan's ``rate_hz``
        until it accepts a frame set, or fault the step after ``timeout_s``, naming the device and what
        is missing. Each refusal is an ``attempt`` event (at most one a second), the acceptance too.
        A pause asked for while waiting takes effect at once (the previous step is already delivered)."""
        if run.acceptor is None:
            return self._capture(run, step, timing)
        period = 1.0 / getattr(run.plan, "rate_hz", 4.0)
        timeout_s = getattr(run.plan, "timeout_s", 60.0)
        deadline = time.monotonic() + timeout_s
        last_event = 0.0
        while True:
            if run.state == RunState.PAUSING:  # nothing of this step is kept yet: pause here
                self._checkpoint(run)
                deadline = time.monotonic() + timeout_s  # and give the full time again after it
            t = time.monotonic()
            delivery = self._capture(run, step, timing)
            accepted, info = run.acceptor.accept(step, delivery.framesets)
            run.feedback = info.get("reason")
            if accepted or t - last_event >= 1.0:
                last_event = t
                self._emit(
                    {
                        "type": "attempt",
                        "rig": self.rig_id,
                        "run_id": run.run_id,
                        "step": step.index,
                        "label": step.label,
                        "accepted": accepted,
                        "time_ns": time.time_ns(),
                        **info,
                    }
                )
            if accepted:
                delivery.note = {k: v for k, v in info.items() if k not in ("device", "reason")}
                return delivery
            if time.monotonic() >= deadline:
                raise DeviceError(
                    info.get("device") or step.cameras[0],
                    f"{step.label}: no frame set accepted within {timeout_s:g} s: "
                    f"{info.get('reason', 'refused')}",
                )
            self._wait(period - (time.monotonic() - t))  # an abort interrupts it at once

    def _environment(self) -> dict[str, Any]:
        """Sensor readings at capture time (air temperature for the water-stress index). A sensor fault
        does not fail the capture: the frames say what went wrong instead of carrying a stale value."""
        out: dict[str, Any] = {}
        for dev in self.devices.values():
            if getattr(dev, "role", None) != "sensor":
                continue
            try:
                out[dev.name] = dev.read(timeout=2.0)
            except DeviceError as exc:
                log.warning("sensor read failed; frames record the error", device=dev.name, error=str(exc))
                out[dev.name] = {"error": str(exc)}
        return out

    def _strobe_pulse(self, run: Run, step: Step) -> tuple[float, float]:
        """A pulse covering every camera's exposure (``sync.strobe_timing``), with a jitter margin
        where the LED driver's longest pulse leaves room for one; ``LimitError`` faults the run."""
        from agent.capture.sync import StrobeLimits, strobe_timing

        strobe = self.devices[step.strobe]
        limits = StrobeLimits.of(strobe)
        exposures = {c: self.devices[c].settings().exposure_us for c in step.cameras}
        rate = getattr(run.plan, "rate_hz", None)
        longest = max((e or 0.0) for e in exposures.values())
        jitter = 20.0 if longest + 40.0 <= limits.max_pulse_us else 0.0
        timing = strobe_timing(exposures, jitter_us=jitter, rate_hz=rate, limits=limits)
        return timing.pulse_us, timing.delay_us

    def _deliver(self, run: Run, step: Step, frameset: FrameSet, pose: dict[str, Any]) -> int:
        """Hand a frame set to the sink; a full spool suspends the run until there is room again
        (the frames wait in memory; the sink skips those already spooled when retried)."""
        plant_identity.tag(run, step, frameset)  # the plant in view, into the frames' metadata
        while True:
            try:
                return self.sink(run, step, frameset, pose)
            except SpoolFull as exc:
                handlers = [s for s in self.suspenders if hasattr(s, "note_full")]
                if not handlers:
                    raise
                for s in handlers:
                    s.note_full(getattr(exc, "needed", 0))
                log.warning("spool full: run suspended", needed=getattr(exc, "needed", None))
                self._suspend(run, self._suspend_reason() or str(exc))
                self._raise_if_aborted()

    def _grab_with_retries(
        self, camera: Any, trigger: Trigger, refire: Callable[[], None] | None = None
    ) -> FrameSet:
        for attempt in range(self.camera_retries + 1):
            self._raise_if_aborted()
            try:
                if attempt and refire is not None:
                    refire()  # a retried grab needs its own light (and trigger edge)
                return camera.grab(trigger, timeout=self.grab_timeout_s)
            except TRANSIENT_CAMERA_ERRORS as exc:  # transient: retry a bounded number of times
                log.warning("grab failed, retrying", device=camera.name, attempt=attempt + 1, error=str(exc))
                if attempt == self.camera_retries:
                    raise
        raise AssertionError("unreachable")
