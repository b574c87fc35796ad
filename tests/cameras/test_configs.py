"""The example camera rigs load, and their numbers hold together (strobe timing, sim variants)."""

from __future__ import annotations

import time
import tomllib
from pathlib import Path

import pytest

from agent.capture.sync import StrobeLimits, TriggerGroup, TriggerGroupSpec
from agent.config import load_config, parse_config
from agent.drivers.base import Trigger
from agent.drivers.registry import build_devices
from agent.errors import LimitError

CONFIG = Path(__file__).resolve().parents[2] / "config"


@pytest.mark.parametrize("name", ["field_stereo", "conveyor_rgbd", "ugv_rgbd"])
def test_example_configs_load(name):
    config = load_config(CONFIG / f"{name}.toml")
    assert config.plans and config.devices_with_role("camera")


def test_field_stereo_strobe_can_light_the_burst_and_refuses_what_it_cannot():
    config = load_config(CONFIG / "field_stereo.toml")
    devices = build_devices(config)  # instantiated, nothing opened
    plan = config.plans["pairs"]
    group = TriggerGroup(
        TriggerGroupSpec(name="pair", cameras=plan.cameras, mode="hardware", strobe=plan.strobe)
    )
    limits = StrobeLimits.of(devices["strobe"])
    exposures = {c: devices[c].options.exposure_us for c in plan.cameras}
    timing = group.strobe_timing(exposures, rate_hz=plan.rate_hz, limits=limits)
    assert timing.pulse_us == pytest.approx(320.0) and timing.duty < limits.max_duty
    with pytest.raises(LimitError):
        group.strobe_timing({c: 9000.0 for c in plan.cameras}, rate_hz=14, limits=limits)


def test_conveyor_sim_variant_streams_colour_and_depth():
    raw = tomllib.loads((CONFIG / "conveyor_rgbd.toml").read_text())
    raw["devices"]["depth"] = {
        "driver": "sim.rgbd",
        "scene": "tuber",
        "width": 160,
        "height": 90,
        "fps": 30.0,
    }
    config = parse_config(raw, "conveyor_rgbd.toml (sim variant)")
    cam = build_devices(config)["depth"]
    cam.open()
    fs = cam.grab(Trigger("t", time.time_ns()), timeout=5)
    assert set(fs.frames) == {"color", "depth"} and fs.frames["depth"].image.dtype.name == "uint16"
