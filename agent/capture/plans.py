"""Capture plans: declarative specs in the rig TOML, expanded up front into the list of steps.

The steps are computed before the run starts and recorded, so the host knows how many frames to expect
and a resumed run knows where it is. Each step is: move -> wait until arrived -> settle -> trigger ->
grab -> hand to the spool -> verify. Every kind implements ``plan_kinds.PlanKind`` (size, devices it
moves, prologue/epilogue/abort actions, trigger rate, acceptor) and is registered by
``register_plan_kind``; the engine knows plans only through that interface.
"""

from __future__ import annotations

from abc import abstractmethod
from dataclasses import asdict, dataclass, field
from typing import Annotated, Any, ClassVar, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator

from agent.capture.plan_kinds import (
    PLAN_KINDS,
    Action,
    Configure,
    FrameAcceptor,
    Home,
    Park,
    register_plan_kind,
)
from agent.drivers.base import Role
from agent.errors import PlanError
from agent.validation import Finite, Int, Text, describe

Name = Text(40, min_length=1)
Coordinate = Finite(ge=0, le=100_000)  # mm from the stage origin (0 .. travel)
Point = tuple[Coordinate, Coordinate, Coordinate]
Strict = ConfigDict(extra="forbid", allow_inf_nan=False)


@dataclass(frozen=True)
class Step:
    index: int
    motion: dict[str, Any] | None  # {"device": name, "angle_deg": a} or {"device": name, "x":, "y":, "z":}
    settle_s: float
    cameras: tuple[str, ...]
    strobe: str | None = None
    label: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
    aux_motion: dict[str, Any] | None = None  # a second axis moved before the main one (e.g. a tilt)
    at_s: float | None = None  # paced plans: when, after the run (or a resumed run) began, to trigger

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["cameras"] = list(self.cameras)
        return out


class _Plan(BaseModel):
    model_config = Strict
    description: Text(2000) = ""
    cameras: list[Name] = Field(min_length=1, max_length=16)
    strobe: Name | None = None
    exposure_us: Finite(ge=1, le=10_000_000) | None = None
    home_on_abort: bool = Field(default=False, description="home the motion axes after an abort")
    # plant identity (agent/capture/plant_identity.py): a label read in view, or positions -> plant ids
    plant_label: Literal["qr", "aruco"] | None = None
    plant_aruco_dictionary: Text(40, pattern=r"^DICT_[0-9A-Z_]+$") = "DICT_4X4_50"
    plant_ids: dict[Name, Text(64, min_length=1)] = Field(default_factory=dict, max_length=10_000)
    # fields that say one thing two ways (views and step_deg) or that a plan computes (frames from
    # duration_s): unless the rig file gave them all, parameters re-derive the ones they do not set
    _derivable: ClassVar[frozenset[str]] = frozenset()

    def _derive(self, name: str, value: Any) -> None:
        self.__dict__[name] = value  # not through __setattr__: stays out of model_fields_set

    def device_refs(self) -> list[tuple[str, str, str]]:
        refs = [(f"cameras[{i}]", Role.CAMERA, c) for i, c in enumerate(self.cameras)]
        if self.strobe:
            refs.append(("strobe", Role.STROBE, self.strobe))
        return refs

    # -- the plan interface (plan_kinds.PlanKind); what every kind must say for itself ---------
    @abstractmethod
    def size(self) -> int: ...

    @abstractmethod
    def steps(self) -> list[Step]: ...

    @abstractmethod
    def moved_devices(self) -> tuple[str, ...]: ...

    # -- what follows from the fields every kind shares -----------------------------------------
    def captured_cameras(self) -> list[str]:
        return list(self.cameras)

    def prologue(self) -> list[Action]:
        """Before the first step still to run: the plan's exposure on every camera it uses."""
        if not self.exposure_us:
            return []
        return [Configure(cam, self.exposure_us) for cam in self.captured_cameras()]

    def epilogue(self) -> list[Action]:
        return []

    def abort_steps(self) -> list[Action]:
        """After a user's abort (never after a fault): home the moved axes with ``home_on_abort``."""
        return [Home(name) for name in self.moved_devices()] if self.home_on_abort else []

    def trigger_rate_hz(self) -> float | None:
        return None

    def acceptor(self) -> FrameAcceptor | None:
        return None

    def with_params(self, params: dict[str, Any]) -> _Plan:
        """A copy with parameters overridden (from a start command), validated like the TOML. A value
        the plan derived (``step_deg`` from ``views``) is derived again from the new parameters."""
        derived_again = set(self._derivable - self.model_fields_set)  # computed: compute again
        if self._derivable & set(params) and not self._derivable <= self.model_fields_set:
            derived_again |= self._derivable - set(params)  # views given: step_deg follows, and back
        base = self.model_dump(exclude=derived_again - set(params))
        try:
            return type(self).model_validate({**base, **params})
        except ValidationError as exc:
            raise PlanError(f"bad plan parameters: {describe(exc, 'params', 'unknown parameter')}") from None


@register_plan_kind
class TurntableSweep(_Plan):
    """Rotate by a step, settle, trigger, grab; optionally several elevation passes.

    A pass is a full turn. Passes differ by the cameras used (``pass_cameras``: a second camera higher
    up) and/or by the angle of a tilt axis (``tilt`` device, a rotary axis, at ``tilt_deg`` per pass).
    """

    kind: Literal["turntable_sweep"] = "turntable_sweep"
    _derivable = frozenset({"views", "step_deg"})
    turntable: Name
    views: Int(ge=1, le=3600) | None = None
    step_deg: Finite(ge=0.01, le=360, description="degrees between views") | None = None
    start_deg: Finite(ge=-360, le=360) = 0.0
    settle_s: Finite(ge=0, le=600) = 2.0
    passes: Int(ge=1, le=16) = 1
    pass_cameras: list[list[Name]] | None = None
    tilt: Name | None = None
    tilt_deg: list[Finite(ge=-180, le=180)] | None = None
    return_home: bool = True

    @model_validator(mode="after")
    def _views_or_step(self) -> TurntableSweep:
        if self.views is None and self.step_deg is None:
            raise ValueError("give views or step_deg")
        if self.views is None:
            self._derive("views", max(1, round(360.0 / self.step_deg)))
        elif self.step_deg is None:
            self._derive("step_deg", 360.0 / self.views)
        elif self.views * self.step_deg > 360.0 + 1e-6:
            raise ValueError(
                f"views = {self.views} at step_deg = {self.step_deg:g} is more than a full turn; "
                "give one of them (the other is derived) or a partial sweep"
            )
        if self.pass_cameras is not None:
            if len(self.pass_cameras) != self.passes or not all(self.pass_cameras):
                raise ValueError(f"pass_cameras needs one non-empty camera list per pass ({self.passes})")
        if (self.tilt is None) != (self.tilt_deg is None):
            raise ValueError("tilt and tilt_deg go together")
        if self.tilt_deg is not None and len(self.tilt_deg) != self.passes:
            raise ValueError(f"tilt_deg needs one angle per pass ({self.passes})")
        return self

    def device_refs(self) -> list[tuple[str, str, str]]:
        refs = [("turntable", Role.TURNTABLE, self.turntable), *super().device_refs()]
        for p, cams in enumerate(self.pass_cameras or []):
            refs += [(f"pass_cameras[{p}][{i}]", Role.CAMERA, c) for i, c in enumerate(cams)]
        if self.tilt:
            refs.append(("tilt", Role.TURNTABLE, self.tilt))
        return refs

    def size(self) -> int:
        return int(self.views) * int(self.passes)

    def moved_devices(self) -> tuple[str, ...]:
        return (self.turntable, self.tilt) if self.tilt else (self.turntable,)

    def captured_cameras(self) -> list[str]:
        if not self.pass_cameras:
            return list(self.cameras)
        return list(dict.fromkeys(c for cams in self.pass_cameras for c in cams))

    def epilogue(self) -> list[Action]:
        return [Home(self.turntable)] if self.return_home else []

    def steps(self) -> list[Step]:
        out = []
        for p in range(self.passes):
            cams = tuple(self.pass_cameras[p]) if self.pass_cameras else tuple(self.cameras)
            tilt = {"device": self.tilt, "angle_deg": self.tilt_deg[p]} if self.tilt else None
            for i in range(self.views):
                angle = (self.start_deg + i * self.step_deg) % 360.0
                out.append(
                    Step(
                        index=len(out),
                        motion={"device": self.turntable, "angle_deg": angle},
                        settle_s=self.settle_s,
                        cameras=cams,
                        strobe=self.strobe,
                        label=f"pass {p + 1} view {i + 1}/{self.views} at {angle:.2f} deg",
                        extra={"pass": p},
                        aux_motion=tilt,
                    )
                )
        return out


@register_plan_kind
class GantryRaster(_Plan):
    """Visit targets (explicit or a grid, serpentine), capture at each; home first, home at the end."""

    kind: Literal["gantry_raster"] = "gantry_raster"
    gantry: Name
    targets: list[Point] | None = Field(default=None, max_length=20_000)
    origin: Point = (0.0, 0.0, 0.0)
    spacing: tuple[Finite(ge=-100_000, le=100_000), Finite(ge=-100_000, le=100_000)] = (100.0, 100.0)
    counts: tuple[Int(ge=1, le=10_000), Int(ge=1, le=10_000)] = (1, 1)
    serpentine: bool = True
    feed_mm_min: Finite(ge=1, le=100_000) | None = None
    settle_s: Finite(ge=0, le=600) = 1.0
    home_first: bool = True
    return_home: bool = True
    park_mm: Point | None = Field(
        default=None,
        description="after an abort, move the gantry here (out of the plants' way); "
        "never after a fault, when the machine's state is not trusted",
    )

    @model_validator(mode="after")
    def _targets(self) -> GantryRaster:
        if self.counts[0] < 1 or self.counts[1] < 1:
            raise ValueError("counts must be at least 1 x 1")
        if self.targets is not None and not self.targets:
            raise ValueError("targets is empty")
        return self

    def device_refs(self) -> list[tuple[str, str, str]]:
        return [("gantry", Role.STAGE, self.gantry), *super().device_refs()]

    def size(self) -> int:
        return len(self.targets) if self.targets is not None else int(self.counts[0]) * int(self.counts[1])

    def moved_devices(self) -> tuple[str, ...]:
        return (self.gantry,)

    def prologue(self) -> list[Action]:
        """The exposure, then homing: always again after a restart, since position is lost."""
        return [*super().prologue(), *([Home(self.gantry)] if self.home_first else [])]

    def epilogue(self) -> list[Action]:
        return [Home(self.gantry)] if self.return_home else []

    def abort_steps(self) -> list[Action]:
        park = [Park(self.gantry, *self.park_mm)] if self.park_mm is not None else []
        return [*super().abort_steps(), *park]

    def target_list(self) -> list[tuple[float, float, float]]:
        if self.targets is not None:
            return [tuple(t) for t in self.targets]
        ox, oy, oz = self.origin
        nx, ny = self.counts
        out = []
        for j in range(ny):
            cols = range(nx)
            if self.serpentine and j % 2 == 1:
                cols = reversed(range(nx))
            for i in cols:
                out.append((ox + i * self.spacing[0], oy + j * self.spacing[1], oz))
        return out

    def steps(self) -> list[Step]:
        return [
            Step(
                index=k,
                motion={"device": self.gantry, "x": x, "y": y, "z": z, "feed_mm_min": self.feed_mm_min},
                settle_s=self.settle_s,
                cameras=tuple(self.cameras),
                strobe=self.strobe,
                label=f"target {k + 1} at ({x:.1f}, {y:.1f}, {z:.1f}) mm",
            )
            for k, (x, y, z) in enumerate(self.target_list())
        ]


@register_plan_kind
class Stream(_Plan):
    """Continuous capture at a rate for a frame count or a duration (the conveyor RGB-D rig)."""

    kind: Literal["stream"] = "stream"
    _derivable = frozenset({"frames"})
    rate_hz: Finite(ge=0.001, le=240) = 10.0
    frames: Int(ge=1, le=10_000_000) | None = None
    duration_s: Finite(ge=0.001, le=30 * 86_400) | None = None

    @model_validator(mode="after")
    def _count(self) -> Stream:
        if self.frames is None and self.duration_s is None:
            raise ValueError("give frames or duration_s")
        if self.frames is None:
            self._derive("frames", max(1, round(self.duration_s * self.rate_hz)))
        return self

    def size(self) -> int:
        return int(self.frames)

    def moved_devices(self) -> tuple[str, ...]:
        return ()

    def trigger_rate_hz(self) -> float | None:
        return self.rate_hz

    def steps(self) -> list[Step]:
        period = 1.0 / self.rate_hz
        return [
            Step(
                index=i,
                motion=None,
                settle_s=0.0,
                cameras=tuple(self.cameras),
                strobe=self.strobe,
                label=f"frame {i + 1}/{self.frames}",
                at_s=i * period,
            )
            for i in range(self.frames)
        ]


@register_plan_kind
class Burst(_Plan):
    """N strobe-synchronised frame sets at a rate, optionally repeated (the field stereo rig on a vehicle).

    Every frame set fires the strobe once; all cameras of the step share the trigger (and its id).
    """

    kind: Literal["burst"] = "burst"
    strobe: Name
    frames: Int(ge=1, le=100_000)
    rate_hz: Finite(ge=0.001, le=240) = 12.0
    bursts: Int(ge=1, le=10_000) = 1
    interval_s: Finite(ge=0, le=86_400, description="pause between two bursts") = 0.0

    def size(self) -> int:
        return int(self.frames) * int(self.bursts)

    def moved_devices(self) -> tuple[str, ...]:
        return ()

    def trigger_rate_hz(self) -> float | None:
        return self.rate_hz

    def steps(self) -> list[Step]:
        period = 1.0 / self.rate_hz
        burst_len = self.frames * period
        out = []
        for b in range(self.bursts):
            t0 = b * (burst_len + self.interval_s)
            for i in range(self.frames):
                out.append(
                    Step(
                        index=len(out),
                        motion=None,
                        settle_s=0.0,
                        cameras=tuple(self.cameras),
                        strobe=self.strobe,
                        label=f"burst {b + 1} frame set {i + 1}/{self.frames}",
                        extra={"burst": b},
                        at_s=t0 + i * period,
                    )
                )
        return out


class CalibrationBoard(BaseModel):
    """The target held up to the cameras. Chessboard: ``columns`` x ``rows`` inner corners (the host's
    convention); ChArUco: squares, with ``marker_mm`` and the ArUco ``dictionary``."""

    model_config = Strict
    kind: Literal["chessboard", "charuco"] = "chessboard"
    columns: Int(ge=2, le=100) = 9
    rows: Int(ge=2, le=100) = 6
    square_mm: Finite(ge=0.1, le=1000) = 25.0
    marker_mm: Finite(ge=0.1, le=1000) | None = None
    dictionary: str = Field(default="DICT_5X5_100", pattern=r"^DICT_[0-9A-Z_]+$")

    @model_validator(mode="after")
    def _charuco(self) -> CalibrationBoard:
        if self.kind == "charuco" and (self.marker_mm is None or self.marker_mm >= self.square_mm):
            raise ValueError("a ChArUco board needs marker_mm smaller than square_mm")
        return self


class CalibrationCoverage(BaseModel):
    """Which views count as new. A view falls in one cell of: board centre on a ``grid`` over the image
    x board size class (``size_edges`` on sqrt(board area / image area), i.e. distance) x tilt class
    (``tilt_edges`` on the foreshortening of the board's outline)."""

    model_config = Strict
    grid: tuple[Int(ge=1, le=10), Int(ge=1, le=10)] = (3, 3)
    size_edges: list[Finite(gt=0, le=10)] = Field(default_factory=lambda: [0.4], max_length=20)
    tilt_edges: list[Finite(gt=0, le=10)] = Field(default_factory=lambda: [0.15], max_length=20)
    min_distance: Finite(
        ge=0,
        le=2,
        description="a view closer than this to an accepted one (board centre, "
        "size and tilt, in image fractions) is a repeat",
    ) = 0.05
    patience_s: Finite(
        ge=0,
        le=3600,
        description="after this long on a view without a new cell, take any view "
        "that is not a repeat (cells a rig cannot reach do not stall it)",
    ) = 5.0

    @model_validator(mode="after")
    def _edges(self) -> CalibrationCoverage:
        if min(self.grid) < 1 or max(self.grid) > 10:
            raise ValueError("grid must be 1..10 cells each way")
        for name in ("size_edges", "tilt_edges"):
            edges = getattr(self, name)
            if edges != sorted(set(edges)) or any(e <= 0 for e in edges):
                raise ValueError(f"{name} must be increasing positive numbers")
        return self


@register_plan_kind
class CalibrationCapture(_Plan):
    """Someone shows a board; keep ``views`` well-spread frame sets with the board in every camera.

    One step per view: the engine grabs at ``rate_hz`` until ``acceptor()`` takes a frame set (board
    found in every image stream of every camera, and a new cell of the coverage or, after
    ``coverage.patience_s``, any view that is not a repeat), or faults the step after ``timeout_s``.
    The host calibrates the recorded run (``python -m host process``)."""

    kind: Literal["calibration"] = "calibration"
    board: CalibrationBoard = Field(default_factory=CalibrationBoard)
    views: Int(ge=3, le=500) = 15
    rate_hz: Finite(ge=0.01, le=60, description="how often to try while waiting for a view") = 4.0
    timeout_s: Finite(ge=0.1, le=3600, description="per view") = 60.0
    coverage: CalibrationCoverage = Field(default_factory=CalibrationCoverage)
    detect_max_px: int = Field(
        default=640,
        strict=True,
        ge=160,
        le=8192,
        description="board detection runs on images downscaled to this long side",
    )
    stereo_pair: tuple[Name, Name] | None = Field(
        default=None,
        description="two of the cameras the host calibrates as a stereo pair (left, right); "
        "a camera with left and right streams is a pair by itself",
    )

    @model_validator(mode="after")
    def _pair(self) -> CalibrationCapture:
        if self.stereo_pair is not None and (
            len(set(self.stereo_pair)) != 2 or not set(self.stereo_pair) <= set(self.cameras)
        ):
            raise ValueError("stereo_pair must name two different cameras of the plan")
        return self

    def steps(self) -> list[Step]:
        return [
            Step(
                index=i,
                motion=None,
                settle_s=0.0,
                cameras=tuple(self.cameras),
                strobe=self.strobe,
                label=f"calibration view {i + 1}/{self.views}",
            )
            for i in range(self.views)
        ]

    def size(self) -> int:
        return int(self.views)

    def moved_devices(self) -> tuple[str, ...]:
        return ()

    def trigger_rate_hz(self) -> float | None:
        return self.rate_hz

    def acceptor(self) -> FrameAcceptor:
        """A fresh per-run judge of frame sets (``accept(step, framesets) -> (bool, info)``)."""
        from agent.capture.calibration import CoverageTracker

        return CoverageTracker(self)


@register_plan_kind
class Schedule(BaseModel):
    """Run another plan every ``every_min`` minutes inside a daily window (board local time).

    Not a plan of steps itself: the agent's scheduler starts the named plan when a slot is due; its
    state (active, last start) is kept on disk so a reboot neither loses nor repeats a slot.
    """

    model_config = Strict
    kind: Literal["schedule"] = "schedule"
    description: Text(2000) = ""
    plan: Name
    every_min: Finite(ge=0.1, le=7 * 24 * 60)
    window_start: str = Field(default="00:00", pattern=r"^([01]\d|2[0-3]):[0-5]\d$")
    window_end: str = Field(default="23:59", pattern=r"^([01]\d|2[0-3]):[0-5]\d$")
    params: dict[Name, Any] = Field(default_factory=dict, max_length=32)
    autostart: bool = Field(default=True, description="active from agent start-up")

    @model_validator(mode="after")
    def _window(self) -> Schedule:
        if self.window_end <= self.window_start:
            raise ValueError("window_end must be after window_start (a window within one day)")
        return self

    def device_refs(self) -> list[tuple[str, str, str]]:
        return []

    def size(self) -> int:
        return 0  # the plan it starts is sized when it starts

    def steps(self) -> list[Step]:
        raise PlanError(f"a schedule has no steps of its own: it runs plan {self.plan!r}")

    def moved_devices(self) -> tuple[str, ...]:
        return ()

    def prologue(self) -> list[Action]:
        return []

    def epilogue(self) -> list[Action]:
        return []

    def abort_steps(self) -> list[Action]:
        return []

    def trigger_rate_hz(self) -> float | None:
        return None

    def acceptor(self) -> FrameAcceptor | None:
        return None

    def with_params(self, params: dict[str, Any]) -> Schedule:
        try:
            return Schedule.model_validate({**self.model_dump(), **params})
        except ValidationError as exc:
            raise PlanError(
                f"bad schedule parameters: {describe(exc, 'params', 'unknown parameter')}"
            ) from None


# every registered kind, told apart by ``kind`` (a config's plans and a journaled plan alike)
PlanSpec = Annotated[Union[tuple(PLAN_KINDS.values())], Field(discriminator="kind")]  # noqa: UP007
_PLAN_ADAPTER = TypeAdapter(PlanSpec)


def plan_from_dict(data: dict[str, Any]) -> Any:
    """Rebuild a plan spec from its JSON dump (a journaled run); raises ``PlanError``."""
    try:
        return _PLAN_ADAPTER.validate_python(data)
    except ValidationError as exc:
        raise PlanError(f"journaled plan no longer validates: {describe(exc)}") from None


def steps_digest(steps: list[Step]) -> str:
    """A short digest of the step list, so a resumed run can tell its plan still expands the same way."""
    import hashlib
    import json

    h = hashlib.sha256()
    for s in steps:
        h.update(json.dumps(s.to_dict(), sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]
