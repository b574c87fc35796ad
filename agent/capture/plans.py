"""Capture plans: declarative specs in the rig TOML, expanded up front into the list of steps.

The steps are computed before the run starts and recorded, so the host knows how many frames to expect
and a resumed run knows where it is. Each step is: move -> wait until arrived -> settle -> trigger ->
grab -> hand to the spool -> verify.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from agent.errors import PlanError


@dataclass(frozen=True)
class Step:
    index: int
    motion: dict[str, Any] | None  # {"device": name, "angle_deg": a} or {"device": name, "x":, "y":, "z":}
    settle_s: float
    cameras: tuple[str, ...]
    strobe: str | None = None
    label: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["cameras"] = list(self.cameras)
        return out


class _Plan(BaseModel):
    model_config = ConfigDict(extra="forbid")
    description: str = ""
    cameras: list[str] = Field(min_length=1)
    strobe: str | None = None
    exposure_us: float | None = Field(default=None, gt=0, le=10_000_000)

    def device_refs(self) -> list[tuple[str, str, str]]:
        refs = [(f"cameras[{i}]", "camera", c) for i, c in enumerate(self.cameras)]
        if self.strobe:
            refs.append(("strobe", "strobe", self.strobe))
        return refs

    def steps(self) -> list[Step]:
        raise NotImplementedError

    def with_params(self, params: dict[str, Any]) -> _Plan:
        """A copy with parameters overridden (from a start command), validated like the TOML."""
        try:
            return type(self).model_validate({**self.model_dump(), **params})
        except ValidationError as exc:
            details = "; ".join(
                f"{'.'.join(str(p) for p in e['loc'])}: "
                f"{'unknown parameter' if e['type'] == 'extra_forbidden' else e['msg']}"
                for e in exc.errors()
            )
            raise PlanError(f"bad plan parameters: {details}") from None


class TurntableSweep(_Plan):
    """Rotate by a step, settle, trigger, grab; optionally several passes (e.g. camera elevations)."""

    kind: Literal["turntable_sweep"] = "turntable_sweep"
    turntable: str
    views: int | None = Field(default=None, ge=1, le=3600)
    step_deg: float | None = Field(default=None, gt=0, le=360)
    start_deg: float = 0.0
    settle_s: float = Field(default=2.0, ge=0, le=600)
    passes: int = Field(default=1, ge=1, le=16)
    return_home: bool = True

    @model_validator(mode="after")
    def _views_or_step(self) -> TurntableSweep:
        if self.views is None and self.step_deg is None:
            raise ValueError("give views or step_deg")
        if self.views is None:
            self.views = max(1, round(360.0 / self.step_deg))
        if self.step_deg is None:
            self.step_deg = 360.0 / self.views
        return self

    def device_refs(self) -> list[tuple[str, str, str]]:
        return [("turntable", "turntable", self.turntable), *super().device_refs()]

    def steps(self) -> list[Step]:
        out = []
        for p in range(self.passes):
            for i in range(self.views):
                angle = (self.start_deg + i * self.step_deg) % 360.0
                out.append(Step(index=len(out), motion={"device": self.turntable, "angle_deg": angle},
                                settle_s=self.settle_s, cameras=tuple(self.cameras), strobe=self.strobe,
                                label=f"pass {p + 1} view {i + 1}/{self.views} at {angle:.2f} deg",
                                extra={"pass": p}))
        return out


class GantryRaster(_Plan):
    """Visit targets (explicit or a grid, serpentine), capture at each; home first, home at the end."""

    kind: Literal["gantry_raster"] = "gantry_raster"
    gantry: str
    targets: list[tuple[float, float, float]] | None = None
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    spacing: tuple[float, float] = (100.0, 100.0)
    counts: tuple[int, int] = (1, 1)
    serpentine: bool = True
    feed_mm_min: float | None = Field(default=None, gt=0, le=100_000)
    settle_s: float = Field(default=1.0, ge=0, le=600)
    home_first: bool = True
    return_home: bool = True

    @model_validator(mode="after")
    def _targets(self) -> GantryRaster:
        if self.counts[0] < 1 or self.counts[1] < 1:
            raise ValueError("counts must be at least 1 x 1")
        if self.targets is not None and not self.targets:
            raise ValueError("targets is empty")
        return self

    def device_refs(self) -> list[tuple[str, str, str]]:
        return [("gantry", "stage", self.gantry), *super().device_refs()]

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
            Step(index=k, motion={"device": self.gantry, "x": x, "y": y, "z": z, "feed_mm_min": self.feed_mm_min},
                 settle_s=self.settle_s, cameras=tuple(self.cameras), strobe=self.strobe,
                 label=f"target {k + 1} at ({x:.1f}, {y:.1f}, {z:.1f}) mm")
            for k, (x, y, z) in enumerate(self.target_list())
        ]


class Stream(_Plan):
    """Continuous capture at a rate for a frame count or a duration (the conveyor RGB-D rig)."""

    kind: Literal["stream"] = "stream"
    rate_hz: float = Field(default=10.0, gt=0, le=240)
    frames: int | None = Field(default=None, ge=1, le=10_000_000)
    duration_s: float | None = Field(default=None, gt=0)

    @model_validator(mode="after")
    def _count(self) -> Stream:
        if self.frames is None and self.duration_s is None:
            raise ValueError("give frames or duration_s")
        if self.frames is None:
            self.frames = max(1, round(self.duration_s * self.rate_hz))
        return self

    def steps(self) -> list[Step]:
        period = 1.0 / self.rate_hz
        return [Step(index=i, motion=None, settle_s=0.0, cameras=tuple(self.cameras), strobe=self.strobe,
                     label=f"frame {i + 1}/{self.frames}", extra={"at_s": i * period})
                for i in range(self.frames)]


PlanSpec = Annotated[TurntableSweep | GantryRaster | Stream, Field(discriminator="kind")]
