"""Rig configuration: TOML validated by pydantic models that reject unknown keys.

Errors name the file, the dotted path of the bad key and what was expected (``ConfigError``). Device
sections are validated in two steps: the ``driver`` kind picks the driver class, whose own ``Options``
model then validates the rest of the section, so each driver owns its options (as Klipper's modules do).
"""

from __future__ import annotations

import os
import re
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from agent.capture.plans import PlanSpec
from agent.drivers.base import Role
from agent.drivers.registry import DRIVERS, driver_class
from agent.errors import ConfigError, DeviceUnavailable, PlanError
from agent.validation import Finite, Int, InvalidInput, Text, quote, validate_strict
from agent.validation import problems as field_problems

EXAMPLES = Path(__file__).resolve().parent / "examples"  # config/ of the source tree, shipped in the wheel


def example_configs() -> dict[str, Path]:
    """The example rigs by name (``sim``, ``turntable_pi`` ...), as installed with the package."""
    return {p.stem: p for p in sorted(EXAMPLES.glob("*.toml"))}


def _default_config() -> Path:
    """config/sim.toml of the source tree (editable installs, the demo), else of the working folder
    (the agent image runs from /opt/phenorig, which holds config/), else the copy in the package."""
    candidates = [
        Path(__file__).resolve().parent.parent / "config" / "sim.toml",
        Path.cwd() / "config" / "sim.toml",
        EXAMPLES / "sim.toml",
    ]
    return next((c for c in candidates if c.is_file()), candidates[0])


DEFAULT_CONFIG = _default_config()
MAX_CONFIG_BYTES = 4 * 1024 * 1024  # a rig file is a few KB; a 50 MB one is a mistake


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=False, allow_inf_nan=False)


def _endpoint(value: str) -> str:
    """A Zenoh locator ``proto/address[:port]``; the port, when given, must be a TCP/UDP port."""
    if "/" not in value:
        raise ValueError("a Zenoh endpoint is proto/address:port, e.g. tcp/0.0.0.0:7447")
    match = re.search(r":(\d+)(#.*)?$", value)
    if match and not 0 <= int(match.group(1)) <= 65535:
        raise ValueError(f"port {match.group(1)} is outside 0..65535")
    return value


Endpoint = Annotated[Text(300, min_length=3), AfterValidator(_endpoint)]


class RigSection(Strict):
    id: str = Field(
        strict=True,
        max_length=63,
        pattern=r"^[a-z0-9][a-z0-9_-]{0,62}$",
        description="rig id used in Zenoh keys",
    )
    description: Text(2000) = ""


class ZenohSection(Strict):
    mode: Literal["peer", "client", "router"] = "peer"
    listen: list[Endpoint] = Field(default_factory=list, max_length=16)
    connect: list[Endpoint] = Field(default_factory=list, max_length=16)
    multicast_scouting: bool = False
    prefix: str = Field(default="phenorig", pattern=r"^[A-Za-z0-9_-]+(/[A-Za-z0-9_-]+)*$")


class PublishSection(Strict):
    frame_encoding: Literal["png", "raw", "zstd"] = "png"
    png_compression: Int(ge=0, le=9) = 1
    # payload checksum named in each frame's metadata: crc32c (verifiable with no package) or xxh3_64
    # (half the CPU on both sides of a raw link; consumers need the xxhash package)
    checksum: Literal["crc32c", "xxh3_64"] = "crc32c"
    preview_width: Int(ge=32, le=1920) = 320
    preview_quality: Int(ge=10, le=95) = 70
    preview_max_fps: Finite(ge=0.01, le=30) = 5.0
    status_period_s: Finite(ge=0.01, le=60) = 1.0


class StorageSection(Strict):
    spool_dir: Path = Path("~/.local/share/phenorig/spool")
    journal_dir: Path = Path("~/.local/share/phenorig/journal")
    spool_max_mb: Finite(ge=0.01, le=16_000_000, description="spool size limit, MB") = 2048.0

    def resolved(self, base: Path) -> StorageSection:
        """Paths relative to the config file's folder, ``~`` expanded."""

        def fix(p: Path) -> Path:
            p = p.expanduser()
            return p if p.is_absolute() else (base / p)

        return StorageSection(
            spool_dir=fix(self.spool_dir), journal_dir=fix(self.journal_dir), spool_max_mb=self.spool_max_mb
        )


class LoggingSection(Strict):
    level: Literal["debug", "info", "warning", "error"] = "info"
    format: Literal["auto", "json", "console"] = "auto"


class WebSection(Strict):
    enabled: bool = False
    host: str = "127.0.0.1"
    port: Int(ge=0, le=65535) = 8080
    token_file: Path | None = None
    tls_cert: Path | None = None
    tls_key: Path | None = None
    trigger_rate_per_min: Int(ge=1, le=6000) = 60
    motion_rate_per_min: Int(ge=1, le=6000) = 60


class EngineSection(Strict):
    grab_timeout_s: Finite(ge=0.01, le=600, description="per grab") = 10.0
    camera_retries: Int(ge=0, le=10, description="transient camera faults per step") = 2
    resume_on_start: bool = Field(
        default=True, description="carry an interrupted run on at start-up (false: restore it paused)"
    )
    resend_after_s: Finite(ge=0.01, le=3600, description="re-send an unacknowledged frame") = 5.0
    host_unreachable_limit_s: (
        Finite(ge=0.01, le=7 * 86_400, description="suspend a run when no host for this long") | None
    ) = None
    pipeline: bool = Field(default=True, description="deliver step k while step k+1 moves")
    schedules_wait_for_clock: bool = Field(
        default=True,
        description="hold schedules while the kernel says the clock is not synchronised (boards without RTC)",
    )


class DeviceSection(BaseModel):
    """``driver`` plus that driver's own validated options."""

    model_config = ConfigDict(arbitrary_types_allowed=True)
    driver: str
    options: Any


class RigConfig(Strict):
    rig: RigSection
    zenoh: ZenohSection = Field(default_factory=ZenohSection)
    publish: PublishSection = Field(default_factory=PublishSection)
    storage: StorageSection = Field(default_factory=StorageSection)
    logging: LoggingSection = Field(default_factory=LoggingSection)
    web: WebSection = Field(default_factory=WebSection)
    engine: EngineSection = Field(default_factory=EngineSection)
    devices: dict[str, DeviceSection]
    plans: dict[str, PlanSpec] = Field(default_factory=dict)
    source: str = "<memory>"

    def devices_with_role(self, role: Role) -> list[str]:
        return [name for name, d in self.devices.items() if driver_class(d.driver).role == role]


_PLAN_ADAPTER = TypeAdapter(PlanSpec)
_NAME_PATTERN = r"^[A-Za-z0-9_-]{1,40}$"


def _problems(exc: ValidationError, prefix: str = "") -> list[tuple[str, str]]:
    # a discriminated union puts the tag in the path: drop it, the plan's own keys are what matter
    return field_problems(exc, prefix, skip=_PLAN_KINDS)


_PLAN_KINDS: set[str] = set()


def parse_config(data: dict[str, Any], source: str = "<memory>") -> RigConfig:
    """Validate a parsed TOML document. Raises ``ConfigError`` listing every problem found."""
    problems: list[tuple[str, str]] = []
    data = dict(data)
    raw_devices = data.pop("devices", None)
    raw_plans = data.pop("plans", {})
    if raw_devices is None:
        problems.append(("devices", "missing: a rig needs at least one [devices.<name>] table"))
        raw_devices = {}
    elif not isinstance(raw_devices, dict):
        problems.append(("devices", "expected tables [devices.<name>]"))
        raw_devices = {}

    devices: dict[str, DeviceSection] = {}
    for name, section in raw_devices.items():
        path = f"devices.{name}"
        if not isinstance(section, dict):
            problems.append((path, "expected a table with a driver key"))
            continue
        if not _valid_name(name):
            problems.append(
                (f"devices.{quote(name)}", "device names are letters, digits, '_' or '-' (at most 40)")
            )
            continue
        section = dict(section)
        kind = section.pop("driver", None)
        if kind is None:
            problems.append((f"{path}.driver", "missing: which driver runs this device"))
            continue
        if not isinstance(kind, str) or kind not in DRIVERS:
            problems.append(
                (f"{path}.driver", f"unknown driver {quote(kind)}; known: {', '.join(sorted(DRIVERS))}")
            )
            continue
        try:
            cls = driver_class(kind)
        except DeviceUnavailable as exc:
            problems.append((f"{path}.driver", str(exc)))
            continue
        try:  # the driver's own model, with the numeric policy of agent.validation
            options = validate_strict(cls.Options, section, path)
        except InvalidInput as exc:
            problems.extend(exc.problems)
            continue
        devices[name] = DeviceSection(driver=kind, options=options)

    plans: dict[str, Any] = {}
    if not isinstance(raw_plans, dict):
        problems.append(("plans", "expected tables [plans.<name>]"))
        raw_plans = {}
    for name, spec in raw_plans.items():
        path = f"plans.{name}"
        if not _valid_name(name):
            problems.append(
                (f"plans.{quote(name)}", "plan names are letters, digits, '_' or '-' (at most 40)")
            )
            continue
        try:
            plans[name] = _PLAN_ADAPTER.validate_python(spec)
        except ValidationError as exc:
            problems.extend(_problems(exc, path))

    try:
        config = RigConfig.model_validate({**data, "devices": {}, "plans": {}, "source": source})
    except ValidationError as exc:
        problems.extend(_problems(exc))
        config = None

    if config is not None:
        config.devices = devices
        config.plans = plans
        problems.extend(_cross_check(config, raw_devices))
    if problems:
        raise ConfigError(source, problems)
    assert config is not None
    return config


def _valid_name(name: Any) -> bool:
    return isinstance(name, str) and re.match(_NAME_PATTERN, name) is not None


def _cross_check(config: RigConfig, raw_devices: dict[str, Any]) -> list[tuple[str, str]]:
    """References between sections: plans name cameras and motion devices that must exist."""
    problems = []
    roles = {}
    for name, section in config.devices.items():
        roles[name] = driver_class(section.driver).role
        for ref_key, ref in getattr(section.options, "device_refs", lambda: {})().items():
            if ref is not None and ref not in raw_devices:
                problems.append((f"devices.{name}.{ref_key}", f"no device named {ref!r} in this rig"))
    for plan_name, plan in config.plans.items():
        for key, wanted_role, value in plan.device_refs():
            path = f"plans.{plan_name}.{key}"
            if value not in raw_devices:
                known = ", ".join(sorted(raw_devices)) or "none"
                problems.append((path, f"no device named {value!r} (devices: {known})"))
            elif value in roles and roles[value] != wanted_role:
                problems.append((path, f"device {value!r} is a {roles[value]}, expected a {wanted_role}"))
    for name, section in config.devices.items():
        problems += [(f"devices.{name}.{key}", why) for key, why in _device_checks(section)]
    problems += _plan_checks(config)
    if (config.web.tls_cert is None) != (config.web.tls_key is None):
        missing = "tls_key" if config.web.tls_key is None else "tls_cert"
        problems.append((f"web.{missing}", "give both tls_cert and tls_key, or neither"))
    return problems


def _device_checks(section: DeviceSection) -> list[tuple[str, str]]:
    """Option values a driver would only trip over later (a scene it cannot build, an odd width)."""
    options, out = section.options, []
    if section.driver.startswith("sim") and isinstance(getattr(options, "scene", None), str):
        from agent.drivers.sim.camera import MOVING_SCENES
        from agent.drivers.sim.scene import SCENE_NAMES

        known = SCENE_NAMES + (MOVING_SCENES if section.driver == "sim.rgbd" else ())
        if options.scene not in known:
            out.append(("scene", f"unknown scene {quote(options.scene)}; known: {', '.join(known)}"))
    travel = _travel(section)
    if travel is not None and any(v <= 0 for v in travel):
        key = "travel_mm" if hasattr(options, "travel_mm") else "max_travel_mm"
        out.append((key, f"each axis needs a positive travel (got {quote(tuple(travel))})"))
    if section.driver == "opencv.sbs_stereo" and (getattr(options, "width", None) or 0) % 2:
        out.append(("width", f"a side-by-side frame splits in two halves: {options.width} is odd"))
    return out


def _travel(section: DeviceSection) -> tuple[float, float, float] | None:
    options = section.options
    return getattr(options, "travel_mm", None) or getattr(options, "max_travel_mm", None)


def _plan_checks(config: RigConfig) -> list[tuple[str, str]]:
    """Schedules name a real plan; gantry targets lie inside the gantry's travel."""
    from agent.capture.plans import GantryRaster, Schedule

    out = []
    for name, plan in config.plans.items():
        if isinstance(plan, Schedule):
            target = config.plans.get(plan.plan)
            if target is None or isinstance(target, Schedule):
                known = ", ".join(n for n, p in config.plans.items() if not isinstance(p, Schedule))
                why = f"no plan named {quote(plan.plan)} (plans: {known or 'none'})"
                out.append((f"plans.{name}.plan", why))
            elif plan.params:
                try:
                    target.with_params(plan.params)
                except PlanError as exc:
                    out.append((f"plans.{name}.params", str(exc)))
        elif isinstance(plan, GantryRaster) and plan.gantry in config.devices:
            travel = _travel(config.devices[plan.gantry])
            if travel is None:
                continue
            for k, point in enumerate(plan.target_list()):
                if any(not 0 <= v <= limit for v, limit in zip(point, travel, strict=True)):
                    out.append(
                        (
                            f"plans.{name}.{'targets' if plan.targets else 'origin'}",
                            f"target {k + 1} at {point} mm is outside the gantry's travel {tuple(travel)} mm",
                        )
                    )
                    break
    return out


def preflight(config: RigConfig) -> list[tuple[str, str]]:
    """What ``run`` needs from the machine, checked without opening a device: storage folders that
    can be created and written, TLS files that can be read. ``check`` and ``run`` both call it."""
    out = []
    storage = config.storage
    for key, folder in (("spool_dir", storage.spool_dir), ("journal_dir", storage.journal_dir)):
        why = _writable_folder(Path(folder).expanduser() / config.rig.id)
        if why:
            out.append((f"storage.{key}", why))
    for key in ("tls_cert", "tls_key"):
        path = getattr(config.web, key)
        if config.web.enabled and path is not None and not os.access(Path(path).expanduser(), os.R_OK):
            out.append((f"web.{key}", f"cannot read {quote(str(path))}"))
    return out


def _writable_folder(folder: Path) -> str | None:
    """None if ``folder`` exists and is writable, or could be created (its nearest existing ancestor is
    a writable folder); else why not. Creates nothing: ``check`` leaves the machine as it was."""
    probe = folder
    while not probe.exists():
        if probe.is_symlink():
            return f"{quote(str(probe))} is a dangling link"
        probe = probe.parent
    if not probe.is_dir():
        return f"cannot create {quote(str(folder))}: {quote(str(probe))} is not a folder"
    if not os.access(probe, os.W_OK | os.X_OK):
        verb = "write in" if probe == folder else "create"
        return f"cannot {verb} {quote(str(folder))}: {quote(str(probe))} is not writable"
    return None


def load_config(path: str | Path | None = None) -> RigConfig:
    """Read and validate a rig TOML file (the simulated rig when ``path`` is None)."""
    file = Path(path) if path is not None else DEFAULT_CONFIG
    source = str(file)
    try:
        raw = file.read_bytes()
    except FileNotFoundError:
        raise ConfigError(source, [("", "file not found")]) from None
    except OSError as exc:
        raise ConfigError(source, [("", f"cannot read: {exc.strerror or exc}")]) from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(source, [("", f"{len(raw)} bytes: a rig file is at most {MAX_CONFIG_BYTES}")])
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise ConfigError(
            source, [("", f"not UTF-8 text (byte {raw[exc.start]:#04x} on line {line})")]
        ) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, [("", f"not valid TOML: {str(exc)[:200]}")]) from None
    except RecursionError:  # thousands of nested inline arrays
        raise ConfigError(source, [("", "not valid TOML: nested too deeply")]) from None
    config = parse_config(data, source)
    config.storage = config.storage.resolved(file.resolve().parent)
    return config


def _register_plan_kinds() -> None:
    from typing import get_args

    for member in get_args(get_args(PlanSpec)[0]):
        _PLAN_KINDS.add(member.model_fields["kind"].default)


_register_plan_kinds()
