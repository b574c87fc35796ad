"""``stage("sfm/mapping")``: name a step of a host pipeline in its errors and time it.

    with stage("thermal/registration", timings, key="registration_s", run=run_id):
        ...

On leaving, the seconds spent go into ``timings[key]`` (``key`` defaults to the name) and into one
structured log line (``stage``, ``seconds``, ``ok`` and the given context, e.g. run and capture).
An exception raised inside keeps its type (callers still catch ``ReconstructionError``) and gets a
``stage`` attribute: the full path of the stages it passed, innermost last ("thermal/capture/
registration"). The host CLI's error boundary prints it: ``error: thermal: [thermal/registration] ...``.
Stages nest per thread and per asyncio task (a context variable), so parallel workers do not mix.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, MutableMapping
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass

import structlog

log = structlog.get_logger("phenorig.stage")

_path: ContextVar[tuple[str, ...]] = ContextVar("phenorig_host_stage", default=())


@dataclass
class StageTimer:
    """What a ``with stage(...) as s`` block sees: its name and, once it ended, its seconds."""

    name: str
    path: str
    started: float
    seconds: float | None = None

    def elapsed(self) -> float:
        """Seconds since the stage began (the final figure once it ended)."""
        return self.seconds if self.seconds is not None else time.perf_counter() - self.started


def current_stage() -> str | None:
    """The path of the stages the caller is inside ("turntable/sfm"), None outside any."""
    path = _path.get()
    return "/".join(path) if path else None


def stage_of(exc: BaseException) -> str | None:
    """The stage an error was raised in (set by ``stage``), None when it came from outside any."""
    value = getattr(exc, "stage", None)
    return value if isinstance(value, str) else None


def _mark(exc: BaseException, path: str) -> None:
    if stage_of(exc) is not None:  # the innermost stage already named it
        return
    try:
        exc.stage = path  # type: ignore[attr-defined]
    except (AttributeError, TypeError):  # an exception type without a __dict__: keep it as it is
        pass


def _joined(parent: tuple[str, ...], name: str) -> tuple[str, ...]:
    """The path of ``name`` inside ``parent``. A qualified name (``thermal/registration``) whose first part
    is already on the path continues from there, so ``thermal`` > ``thermal/run`` > ``thermal/registration``
    reads ``thermal/registration``, not ``thermal/thermal/run/thermal/registration``."""
    parts = tuple(name.split("/"))
    segments = tuple("/".join(parent).split("/")) if parent else ()
    if parts[0] in segments:
        return segments[: segments.index(parts[0])] + parts
    return segments + parts


@contextmanager
def stage(
    name: str,
    timings: MutableMapping[str, float] | None = None,
    *,
    key: str | None = None,
    level: str = "debug",
    **context: object,
) -> Iterator[StageTimer]:
    """Run a block as the named stage (see the module doc). ``level``: the log level of its line."""
    if not name or not isinstance(name, str):
        raise ValueError("a stage needs a name")
    path = _joined(_path.get(), name)
    token = _path.set(path)
    timer = StageTimer(name=name, path="/".join(path), started=time.perf_counter())
    ok = False
    try:
        yield timer
        ok = True
    except BaseException as exc:
        _mark(exc, timer.path)
        raise
    finally:
        _path.reset(token)
        timer.seconds = time.perf_counter() - timer.started
        if timings is not None:
            timings[key or name] = timer.seconds
        getattr(log, level)("stage", stage=timer.path, seconds=round(timer.seconds, 4), ok=ok, **context)
