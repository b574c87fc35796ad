"""The command layer: one place that validates and executes commands, used by the Zenoh queryables
and by the HTTP server alike (no logic written twice).

Each command has a pydantic model for its arguments (unknown keys rejected, NaN/infinity refused);
invalid input raises ``CommandError`` before anything touches a device. Checks that need the rig
(does this device exist, is it the right kind, is a run in the way, how big would this plan be) are
done here too, so a bad request never reaches a driver whichever transport it came from.

The HTTP server uses these same models as its request bodies (``CameraSettingsValues``,
``MoveTarget``, ...), so its OpenAPI schema states exactly the limits enforced here.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from agent.capture.plans import Schedule
from agent.device_commands import DEVICE_PREFIX, DeviceCommands
from agent.drivers.base import Role, role_of
from agent.errors import ArgumentError, CommandError, LimitError, PlanError, RunStateError
from agent.validation import Finite, Int, Text, describe, outside_bounds, quote

if TYPE_CHECKING:
    from agent.daemon import Agent

# A plan bigger than this is refused before its steps are computed (a typo like counts = [1e6, 1e6]
# would otherwise fill the board's memory).
MAX_PLAN_STEPS = 20_000

# Resolution presets offered by the phone page; a camera that cannot switch refuses with a message.
RESOLUTION_PRESETS: dict[str, tuple[int, int]] = {
    "qvga": (320, 240),
    "vga": (640, 480),
    "hd": (1280, 720),
    "full_hd": (1920, 1080),
    "qxga": (2048, 1536),
}


class Args(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


class NoArgs(Args):
    pass


class StartArgs(Args):
    plan: Text(40, min_length=1) = Field(description="name of a plan of the rig file")
    params: dict[str, Any] = Field(
        default_factory=dict,
        max_length=32,
        description="plan parameters to override, validated like the rig file",
    )


class AbortArgs(Args):
    reason: Text(200) = "abort requested"


class CameraSettingsValues(Args):
    """Settings to apply to a camera; omitted fields are left as they are."""

    exposure_us: Finite(ge=1, le=1_000_000, description="exposure, microseconds") | None = None
    gain: Finite(ge=0, le=64, description="analogue gain (ISO / 100)") | None = None
    white_balance_k: Finite(ge=1000, le=15000, description="white balance, kelvin") | None = None
    auto_exposure: bool | None = None
    auto_white_balance: bool | None = None
    preset: Literal["qvga", "vga", "hd", "full_hd", "qxga"] | None = Field(
        default=None, description="resolution preset (instead of width and height)"
    )
    width: Int(ge=16, le=8192) | None = None
    height: Int(ge=16, le=8192) | None = None
    fps: Finite(ge=0.01, le=240) | None = None

    @model_validator(mode="after")
    def _preset_or_size(self) -> CameraSettingsValues:
        if self.preset is not None and (self.width is not None or self.height is not None):
            raise ValueError("give a resolution preset or width/height, not both")
        if (self.width is None) != (self.height is None):
            raise ValueError("give width and height together")
        return self

    def device_values(self) -> dict[str, Any]:
        """The values for ``CameraSettings`` (the preset expanded to width and height)."""
        values = self.model_dump(exclude={"preset", "camera"}, exclude_none=True)
        if self.preset is not None:
            values["width"], values["height"] = RESOLUTION_PRESETS[self.preset]
        return values


class CameraSettingsArgs(CameraSettingsValues):
    camera: Text(40, min_length=1)


class TriggerArgs(Args):
    cameras: list[Text(40, min_length=1)] | None = Field(
        default=None, max_length=16, description="cameras to fire (default: every camera)"
    )


class MoveTarget(Args):
    """A turntable takes ``angle_deg``; a stage takes ``x``/``y``/``z`` in mm (any subset)."""

    angle_deg: Finite(ge=-3600, le=3600) | None = None
    x: Finite(ge=-100_000, le=100_000) | None = None
    y: Finite(ge=-100_000, le=100_000) | None = None
    z: Finite(ge=-100_000, le=100_000) | None = None
    relative: bool = Field(default=False, description="move by these amounts instead of to them")


class MoveArgs(MoveTarget):
    device: Text(40, min_length=1)


class DeviceArgs(Args):
    device: Text(40, min_length=1)


class RunInfoArgs(Args):
    run_id: Text(120) | None = None


class ResendArgs(Args):
    run_id: Text(120) | None = None


class ScheduleToggle(Args):
    active: bool


class ScheduleArgs(ScheduleToggle):
    name: Text(40, min_length=1)


class EventsArgs(Args):
    limit: Int(ge=1, le=200) = 50


COMMAND_ARGS: dict[str, type[Args]] = {
    "status": NoArgs,
    "plans": NoArgs,
    "start": StartArgs,
    "pause": NoArgs,
    "resume": NoArgs,
    "abort": AbortArgs,
    "camera_settings": CameraSettingsArgs,
    "trigger": TriggerArgs,
    "move": MoveArgs,
    "home": DeviceArgs,
    "run_info": RunInfoArgs,
    "resend": ResendArgs,
    "events": EventsArgs,
    "schedule": ScheduleArgs,
}


def parse_args(command: str, raw: dict[str, Any]) -> Args:
    """Validate a command's arguments; ``ArgumentError`` names each bad field (values quoted short)."""
    model = COMMAND_ARGS.get(command)
    if model is None:
        raise CommandError(f"unknown command {quote(command)}; known: {', '.join(sorted(COMMAND_ARGS))}")
    if not isinstance(raw, dict):
        raise ArgumentError(f"{command}: arguments must be a JSON object")
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        raise ArgumentError(f"{command}: {describe(exc, unknown='unknown argument')}") from None


class CommandRouter:
    """Validates commands against the rig, then dispatches them to the agent."""

    def __init__(self, agent: Agent):
        self.agent = agent
        self.device_commands = DeviceCommands(agent)
        self._handlers: dict[str, Callable[[Any], Any]] = {
            "status": lambda a: agent.status(),
            "plans": lambda a: agent.plans(),
            "start": self._start,
            "pause": lambda a: agent.engine.pause(),
            "resume": lambda a: agent.engine.resume(),
            "abort": lambda a: agent.engine.abort(a.reason),
            "camera_settings": self._camera_settings,
            "trigger": self._trigger,
            "move": self._move,
            "home": self._home,
            "run_info": self._run_info,
            "resend": lambda a: {"resent": agent.publisher.resend_pending(a.run_id)},
            "events": lambda a: list(agent.events[-a.limit :]),
            "schedule": self._schedule,
        }

    def __call__(self, command: str, raw: dict[str, Any]) -> Any:
        if command.startswith(DEVICE_PREFIX):  # commands the drivers register (agent.device_commands)
            return self.device_commands.handle(command, raw)
        args = parse_args(command, raw)
        return self.execute(command, args)

    def execute(self, command: str, args: Args) -> Any:
        """Run an already parsed command (the HTTP server parses with the same models)."""
        try:
            return self._handlers[command](args)
        except PlanError as exc:
            raise CommandError(str(exc)) from None

    # -- checks against the rig ---------------------------------------------------------------
    def _device(self, name: str, roles: tuple[Role, ...]) -> Any:
        dev = self.agent.devices.get(name)
        if dev is None:
            known = ", ".join(n for n, d in self.agent.devices.items() if role_of(d) in roles) or "none"
            raise CommandError(f"no device named {name!r} (devices that fit: {known})")
        if role_of(dev) not in roles:
            raise CommandError(f"device {name!r} is a {role_of(dev)}, not a {' or '.join(roles)}")
        return dev

    def _require_idle(self, what: str) -> None:
        engine = self.agent.engine
        if engine.busy():
            raise RunStateError(f"cannot {what} while run {engine.run.run_id} is {engine.run.state.value}")

    # -- handlers -----------------------------------------------------------------------------
    def _start(self, a: StartArgs) -> dict[str, Any]:
        spec = self.agent.config.plans.get(a.plan)
        if spec is None:
            known = ", ".join(sorted(self.agent.config.plans)) or "none"
            raise CommandError(f"no plan named {a.plan!r}; plans: {known}")
        if "kind" in a.params and a.params["kind"] != spec.kind:
            raise CommandError(f"params.kind: plan {a.plan!r} is a {spec.kind}; its kind cannot change")
        try:  # validated like the rig file: a bad parameter is a bad argument
            candidate = spec.with_params(a.params) if a.params else spec
        except PlanError as exc:
            raise ArgumentError(f"start: {exc}") from None
        for key, role, name in candidate.device_refs():
            try:
                self._device(name, (role,))
            except CommandError as exc:
                raise CommandError(f"params.{key}: {exc}") from None
        if isinstance(spec, Schedule):  # starting a schedule turns it on; a run under way does not matter
            if self.agent.scheduler is None:
                raise CommandError(f"schedule {a.plan!r} is not running (the agent has no scheduler)")
            return self.agent.start_plan(a.plan, a.params)
        size = candidate.size()  # known without building the steps
        if size > MAX_PLAN_STEPS:
            raise CommandError(
                f"plan {a.plan!r} would have {size} steps; at most {MAX_PLAN_STEPS} are allowed"
            )
        self._require_idle("start a plan")
        return self.agent.start_plan(a.plan, a.params)

    def _run_info(self, a: RunInfoArgs) -> dict[str, Any]:
        run_id = a.run_id
        if run_id is None:
            if self.agent.engine is None or self.agent.engine.run is None:
                raise RunStateError("no run has been started")  # as pause/resume/abort say it
            run_id = self.agent.engine.run.run_id
        if run_id not in self.agent.runs:
            raise CommandError(f"unknown run {run_id!r}")
        return self.agent.run_info(run_id)

    def _schedule(self, a: ScheduleArgs) -> dict[str, Any]:
        scheduler = self.agent.scheduler
        if scheduler is None or a.name not in scheduler.schedules:
            known = ", ".join(sorted(scheduler.schedules)) if scheduler else "none"
            raise CommandError(f"no schedule named {a.name!r} (schedules: {known})")
        return self.agent.set_schedule(a.name, a.active)

    def _camera_settings(self, a: CameraSettingsArgs) -> dict[str, Any]:
        cam = self._device(a.camera, (Role.CAMERA,))
        values = a.device_values()
        options = getattr(type(cam), "Options", None)  # the camera's own limits, e.g. 2000..10000 K
        bad = outside_bounds(options, values) if options is not None else []
        if bad:
            raise LimitError(a.camera, "; ".join(f"{key}: {why}" for key, why in bad))
        return self.agent.camera_settings(a.camera, values)

    def _trigger(self, a: TriggerArgs) -> dict[str, Any]:
        names = list(dict.fromkeys(a.cameras)) if a.cameras else None
        for name in names or []:
            self._device(name, (Role.CAMERA,))  # every name checked before any camera fires
        if names is None and not self.agent.config.devices_with_role(Role.CAMERA):
            raise CommandError("this rig has no camera")
        self._require_idle("trigger a test capture")
        return self.agent.test_trigger(names)

    def _move(self, a: MoveArgs) -> dict[str, Any]:
        dev = self._device(a.device, (Role.TURNTABLE, Role.STAGE))
        xyz = (a.x, a.y, a.z)
        if role_of(dev) == Role.TURNTABLE and (a.angle_deg is None or any(v is not None for v in xyz)):
            raise CommandError(f"{a.device} is a turntable: give angle_deg only")
        if role_of(dev) == Role.STAGE and (a.angle_deg is not None or all(v is None for v in xyz)):
            raise CommandError(f"{a.device} is a stage: give x, y and/or z (mm), not angle_deg")
        self._require_idle("move")
        return self.agent.move(a.device, angle_deg=a.angle_deg, x=a.x, y=a.y, z=a.z, relative=a.relative)

    def _home(self, a: DeviceArgs) -> dict[str, Any]:
        self._device(a.device, (Role.TURNTABLE, Role.STAGE))
        self._require_idle("home")
        return self.agent.home(a.device)
