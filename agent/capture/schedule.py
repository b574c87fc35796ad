"""Schedules: run a plan every N minutes inside a daily window, surviving reboots.

Slots are aligned to the window start (08:00, 08:20, 08:40 ... for every 20 min from 08:00), in the
board's local time. The state (which schedules are active, when each last started a run) is kept in
``<journal_dir>/schedules.json``, written atomically, so after a reboot a slot that was already run is
not run again, and a slot missed while the board was off is run once (not once per missed slot).
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import structlog

from agent.capture.plans import Schedule
from agent.errors import PhenoRigError, StorageError
from agent.fsutil import atomic_write

log = structlog.get_logger("phenorig.schedule")


def _at(day: datetime, hhmm: str) -> datetime:
    h, m = (int(x) for x in hhmm.split(":"))
    return day.replace(hour=h, minute=m, second=0, microsecond=0)


def slots_of_day(spec: Schedule, day: datetime) -> list[datetime]:
    start, end = _at(day, spec.window_start), _at(day, spec.window_end)
    step = timedelta(minutes=spec.every_min)
    out, t = [], start
    while t <= end:
        out.append(t)
        t += step
    return out


def due_slot(spec: Schedule, now: datetime, last_start: datetime | None) -> datetime | None:
    """The latest slot at or before ``now`` (today) not yet served by ``last_start``, or None."""
    past = [s for s in slots_of_day(spec, now) if s <= now]
    if not past:
        return None
    slot = past[-1]
    if last_start is not None and last_start >= slot:
        return None
    return slot


def next_slot(spec: Schedule, now: datetime) -> datetime:
    for day in (now, now + timedelta(days=1)):
        for s in slots_of_day(spec, day):
            if s > now:
                return s
    raise AssertionError("a daily window always has a slot tomorrow")


class ScheduleState:
    """Persistent schedule state: {name: {"active": bool, "last_start": iso or None, "last_run": id}}."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.data: dict[str, dict[str, Any]] = {}
        if self.path.exists():
            try:
                self.data = json.loads(self.path.read_text())
            except (OSError, ValueError) as exc:
                log.warning("schedule state unreadable; starting afresh", path=str(self.path), error=str(exc))

    def get(self, name: str) -> dict[str, Any]:
        return self.data.setdefault(name, {"active": False, "last_start": None, "last_run": None})

    def save(self) -> None:
        try:
            atomic_write(self.path, json.dumps(self.data, indent=1))
        except OSError as exc:
            raise StorageError(f"cannot save schedule state {self.path}: {exc}") from exc


class Scheduler:
    """Starts the plans of active schedules when their slot is due and the engine is free."""

    def __init__(
        self,
        schedules: dict[str, Schedule],
        state_path: Path,
        start_plan: Callable[[str, dict[str, Any]], dict[str, Any]],
        busy: Callable[[], bool],
        clock: Callable[[], datetime] = datetime.now,
        poll_s: float = 5.0,
        hold: Callable[[], str | None] = lambda: None,
    ):
        """``hold`` says why no slot may start now (e.g. the clock is not synchronised yet), or None."""
        self.schedules = schedules
        self.state = ScheduleState(state_path)
        self.start_plan = start_plan
        self.busy = busy
        self.clock = clock
        self.poll_s = poll_s
        self.hold = hold
        self._held_by: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        for name, spec in schedules.items():
            if name not in self.state.data:  # first time seen: autostart decides; later the saved state
                self.get_state(name)["active"] = spec.autostart
        self.state.save()

    def get_state(self, name: str) -> dict[str, Any]:
        return self.state.get(name)

    def activate(self, name: str, active: bool = True) -> dict[str, Any]:
        self.get_state(name)["active"] = active
        self.state.save()
        return self.status()[name]

    def status(self) -> dict[str, Any]:
        now = self.clock()
        held_by = self.hold()
        out = {}
        for name, spec in self.schedules.items():
            st = self.get_state(name)
            out[name] = {
                "plan": spec.plan,
                "active": st["active"],
                "held_by": held_by,
                "last_start": st["last_start"],
                "last_run": st["last_run"],
                "next_slot": next_slot(spec, now).isoformat(),
            }
        return out

    def tick(self) -> list[str]:
        """Start what is due now; returns the run ids started (one call = one decision, for tests)."""
        started: list[str] = []
        held_by = self.hold()
        if held_by != self._held_by:
            log.info("schedules held" if held_by else "schedules released", reason=held_by)
            self._held_by = held_by
        if held_by:
            return started
        now = self.clock()
        for name, spec in self.schedules.items():
            st = self.get_state(name)
            if not st["active"]:
                continue
            last = datetime.fromisoformat(st["last_start"]) if st["last_start"] else None
            slot = due_slot(spec, now, last)
            if slot is None or self.busy():
                continue
            try:
                run = self.start_plan(spec.plan, dict(spec.params))
            except PhenoRigError as exc:
                log.warning("scheduled run could not start", schedule=name, plan=spec.plan, error=str(exc))
                continue
            st["last_start"], st["last_run"] = now.isoformat(), run.get("run_id")
            self.state.save()
            log.info("scheduled run started", schedule=name, slot=slot.isoformat(), run_id=run.get("run_id"))
            started.append(run.get("run_id"))
        return started

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="scheduler", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)

    def _loop(self) -> None:
        while not self._stop.wait(self.poll_s):
            try:
                self.tick()
            except Exception:
                log.exception("scheduler tick failed")
