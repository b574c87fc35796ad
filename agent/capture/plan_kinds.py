"""What a plan kind tells the engine (Bluesky's lesson: plans yield messages, the engine runs them).

A plan kind is a pydantic model with a ``kind`` literal that implements ``PlanKind``: its size (known
before its steps are built), the steps, the devices it moves, typed actions for before the first step
(``prologue``), after the last (``epilogue``) and after a user's abort (``abort_steps``), the rate its
strobe fires at, and an optional ``FrameAcceptor`` that judges frame sets (calibration). The engine
executes the actions and never looks inside a plan, so a new kind needs no engine change, and one that
misses part of the interface is refused by ``register_plan_kind`` when its module is imported.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, Protocol, get_args, runtime_checkable

from pydantic import BaseModel

from agent.drivers.contract import method_problems


# -- actions the engine executes ----------------------------------------------------------------
@dataclass(frozen=True)
class Configure:
    """Apply an exposure to a camera before the run (the plan's ``exposure_us``)."""

    device: str
    exposure_us: float


@dataclass(frozen=True)
class Home:
    device: str


@dataclass(frozen=True)
class Rotate:
    device: str
    angle_deg: float


@dataclass(frozen=True)
class MoveTo:
    device: str
    x: float | None = None
    y: float | None = None
    z: float | None = None
    feed_mm_min: float | None = None


@dataclass(frozen=True)
class Park:
    """Move a stage out of the plants' way (after a user's abort only: after a fault nothing moves)."""

    device: str
    x: float
    y: float
    z: float


Action = Configure | Home | Rotate | MoveTo | Park


def motion_action(motion: dict[str, Any]) -> Rotate | MoveTo:
    """A step's journaled motion (``{"device", "angle_deg"}`` or ``{"device", "x", "y", "z", ...}``)."""
    if "angle_deg" in motion:
        return Rotate(motion["device"], motion["angle_deg"])
    return MoveTo(
        motion["device"], motion.get("x"), motion.get("y"), motion.get("z"), motion.get("feed_mm_min")
    )


# -- the interface ------------------------------------------------------------------------------
@runtime_checkable
class FrameAcceptor(Protocol):
    """Judges frame sets: the engine grabs again every ``retry_period_s`` until one is accepted, and
    faults the step after ``timeout_s``. ``info`` carries ``reason`` and ``device`` for the events."""

    retry_period_s: float
    timeout_s: float

    def accept(self, step: Any, framesets: list[Any]) -> tuple[bool, dict[str, Any]]: ...


@runtime_checkable
class PlanKind(Protocol):
    kind: str

    def size(self) -> int:
        """Number of steps, computed without building them (a huge plan is refused before)."""
        ...

    def steps(self) -> list[Any]: ...

    def device_refs(self) -> list[tuple[str, str, str]]:
        """(config key, role, device name) of every device the plan names, for the cross-checks."""
        ...

    def moved_devices(self) -> tuple[str, ...]: ...

    def prologue(self) -> list[Action]: ...

    def epilogue(self) -> list[Action]: ...

    def abort_steps(self) -> list[Action]: ...

    def trigger_rate_hz(self) -> float | None: ...

    def acceptor(self) -> FrameAcceptor | None: ...

    def with_params(self, params: dict[str, Any]) -> PlanKind: ...


PLAN_KINDS: dict[str, type[BaseModel]] = {}


def plan_kind_problems(cls: type) -> list[str]:
    """What keeps a class from being a plan kind (empty: it is one)."""
    if not (isinstance(cls, type) and issubclass(cls, BaseModel)):
        return ["is not a pydantic model"]
    field = cls.model_fields.get("kind")
    literal = get_args(field.annotation) if field is not None else ()
    problems = []
    if field is None or len(literal) != 1 or field.annotation != Literal[literal]:
        problems.append("needs a field kind: Literal['<name>'] = '<name>'")
    return problems + method_problems(cls, PlanKind, missing="not implemented")


def register_plan_kind(cls: type[BaseModel]) -> type[BaseModel]:
    """Class decorator: add a plan kind, or fail loudly (``TypeError``) naming what it lacks."""
    problems = plan_kind_problems(cls)
    if problems:
        raise TypeError(
            f"plan kind {cls.__name__} does not implement the plan interface: {'; '.join(problems)}"
        )
    kind = cls.model_fields["kind"].default
    if kind in PLAN_KINDS and PLAN_KINDS[kind] is not cls:
        raise TypeError(
            f"plan kind {kind!r} is registered twice ({PLAN_KINDS[kind].__name__}, {cls.__name__})"
        )
    PLAN_KINDS[kind] = cls
    return cls
