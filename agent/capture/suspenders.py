"""Suspenders: conditions that hold a run in ``paused`` while they last (Bluesky's suspenders).

``check()`` returns why the run must wait, or None. The agent sets up the spool and host ones; the
engine always adds its own ``PaceSuspender``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

if TYPE_CHECKING:
    from agent.capture.plans import Step
    from agent.capture.run import Run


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
