"""Rig configuration: TOML validated by pydantic models that reject unknown keys.

Errors name the file, the dotted path of the bad key and what was expected (``ConfigError``). Device
sections are validated in two steps: the ``driver`` kind picks the driver class, whose own ``Options``
model then validates the rest of the section, so each driver owns its options (as Klipper's modules do).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from agent.capture.plans import PlanSpec
from agent.drivers.registry import DRIVERS, driver_class
from agent.errors import ConfigError, DeviceUnavailable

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


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=False)


class RigSection(Strict):
    id: str = Field(pattern=r"^[a-z0-9][a-z0-9_-]{0,62}$", description="rig id used in Zenoh keys")
    description: str = ""


class ZenohSection(Strict):
    mode: Literal["peer", "client", "router"] = "peer"
    listen: list[str] = Field(default_factory=list)
    connect: list[str] = Field(default_factory=list)
    multicast_scouting: bool = False
    prefix: str = Field(default="phenorig", pattern=r"^[A-Za-z0-9_-]+(/[A-Za-z0-9_-]+)*$")


class PublishSection(Strict):
    frame_encoding: Literal["png", "raw", "zstd"] = "png"
    png_compression: int = Field(default=1, ge=0, le=9)
    preview_width: int = Field(default=320, ge=32, le=1920)
    preview_quality: int = Field(default=70, ge=10, le=95)
    preview_max_fps: float = Field(default=5.0, gt=0, le=30)
    status_period_s: float = Field(default=1.0, gt=0, le=60)


class StorageSection(Strict):
    spool_dir: Path = Path("~/.local/share/phenorig/spool")
    journal_dir: Path = Path("~/.local/share/phenorig/journal")
    spool_max_mb: float = Field(default=2048.0, gt=0)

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
    port: int = Field(default=8080, ge=0, le=65535)
    token_file: Path | None = None
    tls_cert: Path | None = None
    tls_key: Path | None = None
    trigger_rate_per_min: int = Field(default=60, ge=1, le=6000)
    motion_rate_per_min: int = Field(default=60, ge=1, le=6000)


class EngineSection(Strict):
    grab_timeout_s: float = Field(default=10.0, gt=0, le=600, description="per grab")
    camera_retries: int = Field(default=2, ge=0, le=10, description="transient camera faults per step")
    resume_on_start: bool = Field(
        default=True, description="carry an interrupted run on at start-up (false: restore it paused)"
    )
    resend_after_s: float = Field(default=5.0, gt=0, le=3600, description="re-send an unacknowledged frame")
    host_unreachable_limit_s: float | None = Field(
        default=None, gt=0, description="suspend a run when no host for this long"
    )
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

    def devices_with_role(self, role: str) -> list[str]:
        return [name for name, d in self.devices.items() if driver_class(d.driver).role == role]


_PLAN_ADAPTER = TypeAdapter(PlanSpec)
_NAME_PATTERN = r"^[A-Za-z0-9_-]{1,40}$"


def _dotted(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


def _problems(exc: ValidationError, prefix: str = "") -> list[tuple[str, str]]:
    problems = []
    for err in exc.errors():
        loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p.startswith("function-")))
        # a discriminated union puts the tag in the path: drop it, the plan's own keys are what matter
        loc = tuple(p for p in loc if p not in _PLAN_KINDS)
        path = ".".join(filter(None, [prefix, _dotted(loc)])).replace(".[", "[")
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key"
        elif "input" in err and err["type"] != "missing":
            msg = f"{msg} (got {err['input']!r})"
        problems.append((path, msg))
    return problems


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
            problems.append((path, "device names are letters, digits, '_' or '-' (at most 40)"))
            continue
        section = dict(section)
        kind = section.pop("driver", None)
        if kind is None:
            problems.append((f"{path}.driver", "missing: which driver runs this device"))
            continue
        if kind not in DRIVERS:
            problems.append(
                (f"{path}.driver", f"unknown driver {kind!r}; known: {', '.join(sorted(DRIVERS))}")
            )
            continue
        try:
            cls = driver_class(kind)
        except DeviceUnavailable as exc:
            problems.append((f"{path}.driver", str(exc)))
            continue
        try:
            options = cls.Options.model_validate(section)
        except ValidationError as exc:
            problems.extend(_problems(exc, path))
            continue
        devices[name] = DeviceSection(driver=kind, options=options)

    plans: dict[str, Any] = {}
    if not isinstance(raw_plans, dict):
        problems.append(("plans", "expected tables [plans.<name>]"))
        raw_plans = {}
    for name, spec in raw_plans.items():
        path = f"plans.{name}"
        if not _valid_name(name):
            problems.append((path, "plan names are letters, digits, '_' or '-' (at most 40)"))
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


def _valid_name(name: str) -> bool:
    import re

    return re.match(_NAME_PATTERN, name) is not None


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
    return problems


def load_config(path: str | Path | None = None) -> RigConfig:
    """Read and validate a rig TOML file (the simulated rig when ``path`` is None)."""
    file = Path(path) if path is not None else DEFAULT_CONFIG
    source = str(file)
    try:
        text = file.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(source, [("", "file not found")]) from None
    except OSError as exc:
        raise ConfigError(source, [("", f"cannot read: {exc.strerror}")]) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, [("", f"not valid TOML: {exc}")]) from None
    config = parse_config(data, source)
    config.storage = config.storage.resolved(file.resolve().parent)
    return config


def _register_plan_kinds() -> None:
    from typing import get_args

    for member in get_args(get_args(PlanSpec)[0]):
        _PLAN_KINDS.add(member.model_fields["kind"].default)


_register_plan_kinds()
