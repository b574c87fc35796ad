"""The one numeric policy, over every door model: each numeric field of every command model, config
section, plan kind and driver ``Options`` model refuses NaN, infinities, 1e309, subnormal 1e-320,
bool for a number, str for a number (and a float for a count), with a short error naming the field.

The field lists are discovered from the models themselves, so a field added later is covered too.
Hypothesis then throws random JSON-like values at random fields: the answer is always either a valid,
finite model or the one typed error (never another exception)."""

from __future__ import annotations

import math
import types
import typing
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from agent.capture.plans import PlanSpec
from agent.commands import COMMAND_ARGS, parse_args
from agent.config import EngineSection, PublishSection, StorageSection, WebSection, parse_config
from agent.drivers.registry import DRIVERS, driver_class
from agent.errors import ArgumentError, ConfigError, DeviceUnavailable, PlanError
from agent.validation import non_finite

SUBNORMAL = 1e-320
FLOAT_HOSTILE = [math.nan, math.inf, -math.inf, float("1e309"), "NaN", "1e3", "5", True, False, SUBNORMAL]
INT_HOSTILE = [math.nan, math.inf, "1", True, 2.5, SUBNORMAL]

# the fields a driver needs before its numeric fields can be tried
DRIVER_REQUIRED: dict[str, dict[str, Any]] = {
    "gpio.strobe": {"strobe_lines": [17]},
    "grbl.gantry": {"port": "grblsim://g", "max_travel_mm": [300.0, 300.0, 100.0]},
    "ir.turntable": {"port": "irsim://t", "address": 255, "codes": {"start": 1, "stop": 2}, "speed_dps": 6.0},
    "mcu.gantry": {"port": "mcusim://g", "travel_mm": [300.0, 300.0, 100.0]},
    "mcu.sensor": {"port": "mcusim://s"},
    "mcu.strobe": {"port": "mcusim://s"},
    "mcu.turntable": {"port": "mcusim://t"},
    "opencv.sbs_stereo": {"source": "/dev/video0"},
    "opencv.uvc": {"source": "/dev/video0"},
    "thermal.flir_jpeg": {"folder": "/tmp"},
    "thermal.folder": {"folder": "/tmp"},
    "thermal.y16": {"source": "/dev/video0"},
}
# optional nested models with a required field of their own: present in the base, so their numbers are
# tried beside a valid value (the sim cameras' plant tag needs its kind)
OPTIONAL_NESTED: dict[str, dict[str, Any]] = {
    kind: {"plant_tag": {"kind": "aruco", "aruco_id": 7}} for kind in ("sim.camera", "sim.rgbd", "sim.stereo")
}
DEVICES = {
    "tt": {"driver": "sim.turntable"},
    "cam": {"driver": "sim.camera", "width": 64, "height": 48},
    "g": {"driver": "sim.gantry"},
    "s": {"driver": "sim.strobe"},
}
PLANS: dict[str, dict[str, Any]] = {
    "turntable_sweep": {"turntable": "tt", "cameras": ["cam"], "views": 4},
    "gantry_raster": {"gantry": "g", "cameras": ["cam"], "counts": [2, 1]},
    "stream": {"cameras": ["cam"], "frames": 3},
    "burst": {"cameras": ["cam"], "strobe": "s", "frames": 2},
    "calibration": {"cameras": ["cam"]},
    "schedule": {"plan": "base", "every_min": 5},
}
COMMAND_BASE: dict[str, dict[str, Any]] = {
    "start": {"plan": "p"},
    "camera_settings": {"camera": "c"},
    "move": {"device": "d"},
    "home": {"device": "d"},
    "schedule": {"name": "n", "active": True},
}


# -- discovering numeric slots -------------------------------------------------------------------
def _strip(annotation: Any) -> Any:
    while typing.get_origin(annotation) is typing.Annotated:
        annotation = typing.get_args(annotation)[0]
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if any(_strip(a) is str for a in args):  # int | str (a device index or a path): not a number
            return None
        annotation = _strip(args[0]) if len(args) == 1 else None
    return annotation


def _kind(annotation: Any) -> str | None:
    a = _strip(annotation)
    return "float" if a is float else "int" if a is int else None


def numeric_slots(model: type[BaseModel]) -> list[tuple[str, str, Any]]:
    """(field, number kind, how to place a value) for every numeric field, one level into tuples,
    lists and nested models."""
    out = []
    for name, field in model.model_fields.items():
        a = _strip(field.annotation)
        if _kind(a):
            out.append((name, _kind(a), lambda v: v))
        elif typing.get_origin(a) is tuple:
            args = typing.get_args(a)
            kinds = [_kind(x) for x in args]
            if kinds and kinds[0]:
                filler = [1 if k == "int" else 1.0 for k in kinds]
                out.append((name, kinds[0], lambda v, f=filler: [v, *f[1:]]))
        elif typing.get_origin(a) is list and typing.get_args(a) and _kind(typing.get_args(a)[0]):
            out.append((name, _kind(typing.get_args(a)[0]), lambda v: [v]))
        elif isinstance(a, type) and issubclass(a, BaseModel):
            for sub, kind, place in numeric_slots(a):
                out.append((f"{name}.{sub}", kind, lambda v, s=sub, p=place: {s: p(v)}))
    return out


def _hostile(kind: str) -> list[Any]:
    return FLOAT_HOSTILE if kind == "float" else INT_HOSTILE


def _merge(base: dict[str, Any], field: str, value: Any) -> dict[str, Any]:
    top = field.split(".")[0]
    out = dict(base)
    if isinstance(value, dict) and isinstance(base.get(top), dict):
        value = {**base[top], **value}
    out[top] = value
    return out


def _rig(devices: dict[str, Any] | None = None, plans: dict[str, Any] | None = None, **sections: Any):
    return {"rig": {"id": "policy"}, "devices": devices or dict(DEVICES), "plans": plans or {}, **sections}


def _config_refuses(doc: dict[str, Any], field: str) -> str | None:
    """None if ``parse_config`` refuses ``doc`` with a short problem naming ``field``; else why not."""
    try:
        parse_config(doc)
    except ConfigError as exc:
        leaf = field.split(".")[-1]
        if not any(leaf in path for path, _ in exc.problems):
            return f"problems do not name {field}: {exc.problems}"
        if any(len(why) > 300 for _, why in exc.problems):
            return "a problem is over 300 characters"
        return None
    return "accepted"


# -- the exhaustive checks -----------------------------------------------------------------------
def available_drivers() -> dict[str, Any]:
    out = {}
    for kind in sorted(DRIVERS):
        try:
            out[kind] = driver_class(kind)
        except DeviceUnavailable:  # its library is not on this machine: the config refuses it anyway
            continue
    return out


def test_every_driver_options_model_refuses_non_numbers():
    failures, tried = [], 0
    drivers = available_drivers()
    assert len(drivers) >= 18, sorted(drivers)
    for kind, cls in drivers.items():
        base = {"driver": kind, **DRIVER_REQUIRED.get(kind, {}), **OPTIONAL_NESTED.get(kind, {})}
        assert _config_refuses(_rig({"d": base}), "x") == "accepted", kind  # the base itself is valid
        for field, number, place in numeric_slots(cls.Options):
            for value in _hostile(number):
                tried += 1
                why = _config_refuses(_rig({"d": _merge(base, field, place(value))}), field)
                if why:
                    failures.append(f"{kind}.{field} = {value!r}: {why}")
    assert not failures, "\n".join(failures[:30])
    assert tried > 800, tried


def test_every_plan_kind_refuses_non_numbers_in_the_toml_and_as_parameters():
    failures, tried = [], 0
    kinds = {m.model_fields["kind"].default: m for m in typing.get_args(typing.get_args(PlanSpec)[0])}
    assert set(kinds) == set(PLANS)
    for kind, model in kinds.items():
        base = {"kind": kind, **PLANS[kind]}
        plans = {"base": {"kind": "stream", "cameras": ["cam"], "frames": 1}}
        valid = parse_config(_rig(plans={**plans, "p": base})).plans["p"]
        for field, number, place in numeric_slots(model):
            for value in _hostile(number):
                tried += 1
                why = _config_refuses(_rig(plans={**plans, "p": _merge(base, field, place(value))}), field)
                if why:
                    failures.append(f"toml {kind}.{field} = {value!r}: {why}")
                try:  # the same value as a start parameter (HTTP, Zenoh, --param)
                    valid.with_params(_merge({}, field, place(value)))
                    failures.append(f"param {kind}.{field} = {value!r}: accepted")
                except PlanError as exc:
                    if field.split(".")[-1] not in str(exc) or len(str(exc)) > 400:
                        failures.append(f"param {kind}.{field}: {exc}")
    assert not failures, "\n".join(failures[:30])
    assert tried > 300, tried


@pytest.mark.parametrize("section", [PublishSection, StorageSection, WebSection, EngineSection])
def test_every_config_section_refuses_non_numbers(section):
    name = section.__name__.removesuffix("Section").lower()
    failures = []
    slots = numeric_slots(section)
    assert slots
    for field, number, place in slots:
        for value in _hostile(number):
            why = _config_refuses(_rig(**{name: {field: place(value)}}), field)
            if why:
                failures.append(f"{name}.{field} = {value!r}: {why}")
    assert not failures, "\n".join(failures)


def test_every_command_model_refuses_non_numbers():
    failures, tried = [], 0
    for command, model in COMMAND_ARGS.items():
        base = COMMAND_BASE.get(command, {})
        parse_args(command, base)  # the base is valid
        for field, number, place in numeric_slots(model):
            for value in _hostile(number):
                tried += 1
                try:
                    parse_args(command, _merge(base, field, place(value)))
                    failures.append(f"{command}.{field} = {value!r}: accepted")
                except ArgumentError as exc:
                    if field not in str(exc) or len(str(exc)) > 300:
                        failures.append(f"{command}.{field}: {exc}")
    assert not failures, "\n".join(failures)
    assert tried > 80, tried


def test_an_error_quotes_at_most_about_80_characters_of_a_huge_value():
    with pytest.raises(ArgumentError) as caught:
        parse_args("camera_settings", {"camera": "c", "preset": "p" * 60_000})
    assert len(str(caught.value)) < 400
    with pytest.raises(ConfigError) as caught:
        parse_config({"rig": {"id": "X" * 50_000_000}, "devices": DEVICES})
    assert len(str(caught.value)) < 400


# -- random values, random fields ----------------------------------------------------------------
JSONISH = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(10**30), max_value=10**30)
    | st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True)
    | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)
COMMAND_FIELDS = [(c, f) for c, m in COMMAND_ARGS.items() for f in m.model_fields]


@settings(max_examples=200, deadline=None, database=None, suppress_health_check=list(HealthCheck))
@given(st.sampled_from(COMMAND_FIELDS), JSONISH)
def test_a_command_is_either_valid_and_finite_or_one_argument_error(slot, value):
    command, field = slot
    try:
        args = parse_args(command, {**COMMAND_BASE.get(command, {}), field: value})
    except ArgumentError as exc:
        assert "\n" not in str(exc) and len(str(exc)) < 600
        return
    assert not non_finite(args), args


CONFIG_SLOTS = [("engine", f) for f in EngineSection.model_fields] + [
    ("publish", f) for f in PublishSection.model_fields
]
DEVICE_SLOTS = [(k, f) for k, cls in available_drivers().items() for f in cls.Options.model_fields]


@settings(max_examples=200, deadline=None, database=None, suppress_health_check=list(HealthCheck))
@given(st.sampled_from(CONFIG_SLOTS + DEVICE_SLOTS), JSONISH)
def test_a_config_is_either_valid_and_finite_or_one_config_error(slot, value):
    where, field = slot
    if where in DRIVERS:
        doc = _rig({"d": {"driver": where, **DRIVER_REQUIRED.get(where, {}), field: value}})
    else:
        doc = _rig(**{where: {field: value}})
    try:
        config = parse_config(doc)
    except ConfigError as exc:
        assert all(len(why) < 600 for _, why in exc.problems)
        return
    assert not non_finite(config.model_dump()), config
    assert not any(non_finite(d.options) for d in config.devices.values())
