"""The command layer: one place that validates and executes commands, used by the Zenoh queryables
and by the HTTP server alike (no logic written twice).

Each command has a pydantic model for its arguments (unknown keys rejected); invalid input raises
``CommandError`` before anything touches a device.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from agent.errors import CommandError, PlanError

if TYPE_CHECKING:
    from agent.daemon import Agent


class Args(BaseModel):
    model_config = ConfigDict(extra="forbid")


class NoArgs(Args):
    pass


class StartArgs(Args):
    plan: str = Field(min_length=1, max_length=40)
    params: dict[str, Any] = Field(default_factory=dict)


class AbortArgs(Args):
    reason: str = Field(default="abort requested", max_length=200)


class CameraSettingsArgs(Args):
    camera: str = Field(min_length=1, max_length=40)
    exposure_us: float | None = Field(default=None, ge=1, le=1_000_000)
    gain: float | None = Field(default=None, ge=0, le=64)
    white_balance_k: float | None = Field(default=None, ge=1000, le=15000)
    auto_exposure: bool | None = None
    auto_white_balance: bool | None = None
    width: int | None = Field(default=None, ge=16, le=8192)
    height: int | None = Field(default=None, ge=16, le=8192)
    fps: float | None = Field(default=None, gt=0, le=240)


class TriggerArgs(Args):
    cameras: list[str] | None = Field(default=None, max_length=16)


class MoveArgs(Args):
    device: str = Field(min_length=1, max_length=40)
    angle_deg: float | None = Field(default=None, ge=-3600, le=3600)
    x: float | None = Field(default=None, ge=-100_000, le=100_000)
    y: float | None = Field(default=None, ge=-100_000, le=100_000)
    z: float | None = Field(default=None, ge=-100_000, le=100_000)
    relative: bool = False


class DeviceArgs(Args):
    device: str = Field(min_length=1, max_length=40)


class RunInfoArgs(Args):
    run_id: str | None = Field(default=None, max_length=120)


class ResendArgs(Args):
    run_id: str | None = Field(default=None, max_length=120)


COMMAND_ARGS: dict[str, type[Args]] = {
    "status": NoArgs, "plans": NoArgs, "start": StartArgs, "pause": NoArgs, "resume": NoArgs,
    "abort": AbortArgs, "camera_settings": CameraSettingsArgs, "trigger": TriggerArgs, "move": MoveArgs,
    "home": DeviceArgs, "run_info": RunInfoArgs, "resend": ResendArgs,
}


def parse_args(command: str, raw: dict[str, Any]) -> Args:
    model = COMMAND_ARGS.get(command)
    if model is None:
        raise CommandError(f"unknown command {command!r}; known: {', '.join(sorted(COMMAND_ARGS))}")
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        details = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or 'arguments'}: "
            f"{'unknown argument' if e['type'] == 'extra_forbidden' else e['msg']}"
            for e in exc.errors())
        raise CommandError(f"{command}: {details}") from None


class CommandRouter:
    """Dispatches validated commands to the agent."""

    def __init__(self, agent: Agent):
        self.agent = agent
        self._handlers: dict[str, Callable[[Any], Any]] = {
            "status": lambda a: agent.status(),
            "plans": lambda a: agent.plans(),
            "start": lambda a: agent.start_plan(a.plan, a.params),
            "pause": lambda a: agent.engine.pause(),
            "resume": lambda a: agent.engine.resume(),
            "abort": lambda a: agent.engine.abort(a.reason),
            "camera_settings": self._camera_settings,
            "trigger": lambda a: agent.test_trigger(a.cameras),
            "move": self._move,
            "home": lambda a: agent.home(a.device),
            "run_info": lambda a: agent.run_info(a.run_id),
            "resend": lambda a: {"resent": agent.publisher.resend_pending(a.run_id)},
        }

    def __call__(self, command: str, raw: dict[str, Any]) -> Any:
        args = parse_args(command, raw)
        try:
            return self._handlers[command](args)
        except PlanError as exc:
            raise CommandError(str(exc)) from None

    def _camera_settings(self, a: CameraSettingsArgs) -> dict[str, Any]:
        values = a.model_dump(exclude={"camera"}, exclude_none=True)
        return self.agent.camera_settings(a.camera, values)

    def _move(self, a: MoveArgs) -> dict[str, Any]:
        return self.agent.move(a.device, angle_deg=a.angle_deg, x=a.x, y=a.y, z=a.z, relative=a.relative)
