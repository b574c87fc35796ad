"""Commands that drivers register for themselves (Klipper's way), served by the one command layer.

A driver offers ``commands()`` (``agent.drivers.base.Commandable``): named ``CommandSpec``s, each with a
pydantic argument model. This module is the one place that serves them, whichever door a request came
through:

- Zenoh: a query on ``<prefix>/<rig>/cmd/device/<device>/<command>`` (JSON arguments) reaches
  ``CommandRouter`` like every command; the router hands ``device/...`` names to ``DeviceCommands``.
- HTTP: ``POST /api/devices/<device>/commands/<command>``, one route per device command generated from
  the specs (``add_routes``), so each appears in the OpenAPI schema with its argument model.
- ``python -m agent commands --config FILE`` lists them (``catalogue``), and status lists each device's
  command names.

Every execution is checked first (the device exists and offers the command, the arguments validate, no
run is moving the device) and then logged as a ``device_command`` event naming who sent it (the client
address and which token) and whether it cleared an alarm.
"""

from __future__ import annotations

import hashlib
import threading
import time
from typing import TYPE_CHECKING, Annotated, Any

import structlog
from pydantic import ValidationError

from agent.drivers.base import Commandable, CommandArgs, CommandSpec
from agent.errors import ArgumentError, CommandError, DeviceError, RunStateError
from agent.validation import describe

if TYPE_CHECKING:
    from agent.daemon import Agent

log = structlog.get_logger("phenorig.device_commands")

DEVICE_PREFIX = "device/"  # command names device/<device>/<command> (Zenoh key tail)


def specs_of(dev: Any) -> list[CommandSpec]:
    """The commands a device registers (none for a device without ``commands()``)."""
    return list(dev.commands()) if isinstance(dev, Commandable) else []


def describe_args(model: type[CommandArgs]) -> str:
    """One line per argument model: ``dx = 0.0 [-5000, 5000] (X increment, mm)``."""
    props = model.model_json_schema().get("properties", {})
    parts = []
    for name, field in model.model_fields.items():
        p = props.get(name, {})
        lo = p.get("minimum", p.get("exclusiveMinimum"))
        hi = p.get("maximum", p.get("exclusiveMaximum"))
        for alt in p.get("anyOf", []):
            lo = alt.get("minimum", alt.get("exclusiveMinimum", lo))
            hi = alt.get("maximum", alt.get("exclusiveMaximum", hi))
        bounds = (
            f" [{'' if lo is None else lo}, {'' if hi is None else hi}]" if (lo, hi) != (None, None) else ""
        )
        default = "" if field.is_required() else f" = {field.default}"
        extra = f" ({field.description})" if field.description else ""
        parts.append(f"{name}{default}{bounds}{extra}")
    return "; ".join(parts) or "none"


def catalogue(devices: dict[str, Any], key_base: str = "<prefix>/<rig>") -> dict[str, list[dict[str, Any]]]:
    """Every device's commands with their doors and argument schemas (for the CLI and docs)."""
    out: dict[str, list[dict[str, Any]]] = {}
    for name, dev in devices.items():
        out[name] = [
            {
                "command": spec.name,
                "summary": spec.summary,
                "moves": spec.moves,
                "clears_alarm": spec.clears_alarm,
                "args": describe_args(spec.args),
                "schema": spec.args.model_json_schema(),
                "zenoh": f"{key_base}/cmd/{DEVICE_PREFIX}{name}/{spec.name}",
                "http": f"POST /api/devices/{name}/commands/{spec.name}",
            }
            for spec in specs_of(dev)
        ]
    return out


def print_catalogue(config: Any, as_json: bool = False) -> int:
    """``python -m agent commands``: each device's commands, doors and arguments (no device opened)."""
    import json

    from agent.drivers.registry import build_devices

    devices = build_devices(config)
    cat = catalogue(devices, f"{config.zenoh.prefix}/{config.rig.id}")
    if as_json:
        print(json.dumps(cat, indent=2))
        return 0
    for name, specs in cat.items():
        print(f"{name} ({config.devices[name].driver}): " + ("" if specs else "no commands"))
        for spec in specs:
            print(f"  {spec['command']:<11} {spec['summary']}")
            print(f"  {'':<11} args: {spec['args']}")
            print(f"  {'':<11} zenoh {spec['zenoh']} | http {spec['http']}")
    return 0


class DeviceCommands:
    """Validates and runs device commands for the agent; one device command at a time per device."""

    def __init__(self, agent: Agent):
        self.agent = agent
        self._locks: dict[str, threading.Lock] = {}

    # -- lookup and validation ----------------------------------------------------------------
    def spec(self, device: str, command: str) -> tuple[Any, CommandSpec]:
        dev = self.agent.devices.get(device)
        if dev is None:
            known = ", ".join(n for n, d in self.agent.devices.items() if specs_of(d)) or "none"
            raise CommandError(f"no device named {device!r} (devices with commands: {known})")
        specs = {s.name: s for s in specs_of(dev)}
        if command not in specs:
            offered = ", ".join(sorted(specs)) or "none"
            raise CommandError(f"{device} has no command {command!r}; its commands: {offered}")
        return dev, specs[command]

    def parse(self, device: str, command: str, raw: Any) -> CommandArgs:
        _, spec = self.spec(device, command)
        if not isinstance(raw, dict):
            raise ArgumentError(f"{device}/{command}: arguments must be a JSON object")
        try:
            return spec.args.model_validate(raw)
        except ValidationError as exc:
            raise ArgumentError(f"{device}/{command}: {describe(exc, unknown='unknown argument')}") from None

    def handle(self, name: str, raw: Any, client: str = "zenoh") -> dict[str, Any]:
        """A ``device/<device>/<command>`` name from the command router (the Zenoh door)."""
        parts = name[len(DEVICE_PREFIX) :].split("/")
        if len(parts) != 2 or not all(parts):
            raise CommandError(f"device commands are named {DEVICE_PREFIX}<device>/<command>, not {name!r}")
        device, command = parts
        return self.execute(device, command, self.parse(device, command, raw), client)

    def _require_not_in_run(self, device: str, spec: CommandSpec) -> None:
        engine = self.agent.engine
        if not spec.moves or engine is None or not engine.busy():
            return
        run = engine.run
        if device in {name for _, _, name in run.plan.device_refs()}:
            raise RunStateError(
                f"cannot {spec.name} {device} while run {run.run_id} ({run.state.value}) moves it; "
                f"pause or abort the run first"
            )

    # -- execution ----------------------------------------------------------------------------
    def execute(self, device: str, command: str, args: CommandArgs, client: str) -> dict[str, Any]:
        dev, spec = self.spec(device, command)
        self._require_not_in_run(device, spec)
        lock = self._locks.setdefault(device, threading.Lock())
        if not lock.acquire(timeout=0.5):
            raise RunStateError(f"{device} is busy with another command; try again when it has finished")
        try:
            return self._run(dev, spec, args, client)
        finally:
            lock.release()

    def _run(self, dev: Any, spec: CommandSpec, args: CommandArgs, client: str) -> dict[str, Any]:
        before = _health(dev)
        started = time.monotonic()
        event: dict[str, Any] = {
            "type": "device_command",
            "rig": self.agent.config.rig.id,
            "device": dev.name,
            "command": spec.name,
            "args": args.model_dump(mode="json"),
            "by": client,
            "alarm_before": before.get("alarm"),
        }
        log.info("device command", device=dev.name, command=spec.name, by=client)
        try:
            value = spec.run(args)
        except DeviceError as exc:
            self._publish(event, started, dev, ok=False, error=str(exc))
            raise
        after = self._publish(event, started, dev, ok=True)
        return {
            "device": dev.name,
            "command": spec.name,
            "result": value,
            "seconds": event["seconds"],
            "health": after,
            "cleared_alarm": event["cleared_alarm"],
        }

    def _publish(self, event: dict[str, Any], started: float, dev: Any, **outcome: Any) -> dict[str, Any]:
        after = _health(dev)
        event.update(
            outcome,
            seconds=round(time.monotonic() - started, 3),
            alarm_after=after.get("alarm"),
            cleared_alarm=event["alarm_before"] is not None and after.get("alarm") is None and outcome["ok"],
            time_ns=time.time_ns(),
        )
        self.agent.publish_event(event)
        return after


def _health(dev: Any) -> dict[str, Any]:
    try:
        return dict(dev.health())
    except Exception as exc:  # a health report must not hide the command's own outcome
        return {"ok": False, "error": str(exc)}


# -- the HTTP door ---------------------------------------------------------------------------
def http_client(request: Any, cookie_name: str) -> str:
    """Who sent an HTTP request: address, which credential (a fingerprint, never the token), agent."""
    header = request.headers.get("authorization", "")
    token, how = (header[7:].strip(), "bearer") if header[:7].lower() == "bearer " else (None, "cookie")
    token = token or request.cookies.get(cookie_name) or ""
    fingerprint = hashlib.sha256(token.encode()).hexdigest()[:8]
    host = request.client.host if request.client else "unknown"
    agent = request.headers.get("user-agent", "")[:60]
    return f"http {host} {how} token {fingerprint}" + (f" ({agent})" if agent else "")


def add_routes(app: Any, web: Any, dependencies: list[Any], cookie_name: str) -> None:
    """One ``POST /api/devices/<device>/commands/<command>`` route per registered device command."""
    for device, dev in web.agent.devices.items():
        for spec in specs_of(dev):
            app.add_api_route(
                f"/api/devices/{device}/commands/{spec.name}",
                _endpoint(web, device, spec, cookie_name),
                methods=["POST"],
                tags=["device commands"],
                summary=f"{device}: {spec.summary}",
                dependencies=dependencies,
                name=f"{device}_{spec.name}",
            )


def _endpoint(web: Any, device: str, spec: CommandSpec, cookie_name: str) -> Any:
    """The route function, with a signature FastAPI reads: the request and the spec's body model."""
    import inspect

    from fastapi import Body, Request

    def endpoint(request: Any, body: Any = None) -> dict[str, Any]:
        commands = web.agent.router.device_commands
        args = body if body is not None else commands.parse(device, spec.name, {})
        return commands.execute(device, spec.name, args, http_client(request, cookie_name))

    kind = inspect.Parameter.POSITIONAL_OR_KEYWORD
    endpoint.__signature__ = inspect.Signature(  # type: ignore[attr-defined]
        [
            inspect.Parameter("request", kind, annotation=Request),
            inspect.Parameter("body", kind, default=None, annotation=Annotated[spec.args | None, Body()]),
        ],
        return_annotation=dict[str, Any],
    )
    return endpoint
