"""The run engine: executes a plan's steps with explicit run states.

States and legal transitions (every transition is published as an event and journaled)::

    idle -> running -> (pausing -> paused -> running)* -> completed
                    \\-> aborting -> aborted          (abort is immediate)
                    \\-> faulted                      (a device fault; the rig is made safe)
    running -> paused                                 (a suspender holds, or the agent shuts down)
    idle -> paused                                    (a journaled run restored in its paused state)

Pause is deferred to the next checkpoint (before a step, when the previous one has settled and been
delivered). Suspenders (spool full, host unreachable, a paced run behind its rate) pause the run while their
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
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import structlog

from agent.capture import plant_identity
from agent.capture.journal import Journal, JournaledRun, RunJournal
from agent.capture.plan_kinds import (
    Action,
    Configure,
    Home,
    MoveTo,
    Park,
    PlanKind,
    Rotate,
    motion_action,
)
from agent.capture.plans import Step, plan_from_dict, steps_digest
from agent.capture.run import FINAL, TRANSITIONS, Run, RunState, StepTiming, _Delivery, new_run_id
from agent.capture.suspenders import ConditionSuspender, PaceSuspender, SpoolSuspender, Suspender
from agent.drivers.base import MOTION_ROLES, CameraSettings, Devices, FrameSet, Role, Trigger, of_role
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

# the engine's public names, wherever they now live (``from agent.capture.engine import ...`` keeps working)
__all__ = ["FINAL", "TRANSITIONS", "ConditionSuspender", "PaceSuspender", "Run", "RunEngine"]
__all__ += ["RunState", "SpoolSuspender", "StepTiming", "Suspender", "new_run_id"]


# a vanished camera is transient too: its next grab reopens it by hardware id (never mixing frames
# of two connections in one frame set)
TRANSIENT_CAMERA_ERRORS = (DeviceTimeout, ProtocolError, DeviceDisconnected)


class AbortRequested(PhenoRigError):
    pass


class RunEngine:
    """Runs one plan at a time on a background thread."""

    def __init__(
        self,
        rig_id: str,
        devices: Devices,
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

    def start(self, plan_name: str, plan: PlanKind) -> Run:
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
        return self.run.timing_summary() if self.run is not None else None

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
        for dev in of_role(self.devices, *MOTION_ROLES).values():
            try:
                dev.stop()
            except Exception:
                log.exception("stop failed", device=dev.name)

    def _safe_all(self) -> None:
        for dev in self.devices.values():
            dev.safe()  # never raises: strobes off, motion stopped (feed hold)

    def _home_after_abort(self, run: Run) -> None:
        """The optional part of the safe state after a user's abort (the plan's ``abort_steps``: home
        and/or park); each is tried, a failure is logged and the next still runs."""
        for action in run.plan.abort_steps():
            try:
                self._perform(action)
                log.info("after abort", action=type(action).__name__, device=action.device)
            except Exception as exc:
                log.warning(
                    "after abort failed", action=type(action).__name__, device=action.device, error=str(exc)
                )

    def _perform(self, action: Action) -> None:
        """Execute one of the plan's typed actions (plan_kinds) on its device."""
        dev = self.devices[action.device]
        if isinstance(action, Configure):
            dev.configure(CameraSettings(exposure_us=action.exposure_us))
        elif isinstance(action, Home):
            dev.home()
        elif isinstance(action, Rotate):
            dev.rotate_to(action.angle_deg)
        elif isinstance(action, MoveTo):
            dev.move_to(action.x, action.y, action.z, action.feed_mm_min)
        elif isinstance(action, Park):
            dev.move_to(action.x, action.y, action.z)
        else:
            raise PlanError(f"the engine cannot execute {action!r}")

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
            run.acceptor = run.plan.acceptor()
            self._prologue(run)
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
            for action in run.plan.epilogue():
                self._perform(action)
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
        for dev in of_role(self.devices, *MOTION_ROLES).values():
            pose.update(dev.pose())
        return pose

    def _prologue(self, run: Run) -> None:
        """The plan's prologue (exposure, homing) before the first step still to run; a run resumed
        after a restart homes again, since position is lost."""
        if run.next_step >= len(run.steps):
            return
        for action in run.plan.prologue():
            self._raise_if_aborted()
            self._perform(action)

    def _move_and_settle(self, step: Step, timing: StepTiming) -> None:
        t = time.monotonic()
        for motion in (step.aux_motion, step.motion):
            if motion:
                self._perform(motion_action(motion))  # motion faults propagate at once: no retries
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
        """Capture a step; with a plan's acceptor (calibration), grab again every ``retry_period_s``
        until it accepts a frame set, or fault the step after its ``timeout_s``, naming the device and
        what is missing. Each refusal is an ``attempt`` event (at most one a second), the acceptance too.
        A pause asked for while waiting takes effect at once (the previous step is already delivered)."""
        if run.acceptor is None:
            return self._capture(run, step, timing)
        period, timeout_s = run.acceptor.retry_period_s, run.acceptor.timeout_s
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
        for dev in of_role(self.devices, Role.SENSOR).values():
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
        rate = run.plan.trigger_rate_hz()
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
                handlers = [s for s in self.suspenders if isinstance(s, SpoolSuspender)]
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
