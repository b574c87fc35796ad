"""Config validation: one clear message per bad file, naming the file, the key path and what was expected."""

from __future__ import annotations

import subprocess
import sys

import pytest

from agent.config import DEFAULT_CONFIG, load_config
from agent.errors import ConfigError
from tests.skeleton.helpers import REPO

GOOD = """
[rig]
id = "r1"

[devices.turntable]
driver = "sim.turntable"

[devices.cam0]
driver = "sim.camera"
stage = "turntable"

[plans.sweep]
kind = "turntable_sweep"
turntable = "turntable"
views = 4
cameras = ["cam0"]
"""


def write(tmp_path, text):
    p = tmp_path / "rig.toml"
    p.write_text(text)
    return p


def problems(tmp_path, text):
    with pytest.raises(ConfigError) as info:
        load_config(write(tmp_path, text))
    return info.value


def test_default_config_is_the_simulated_rig():
    config = load_config()
    assert config.source == str(DEFAULT_CONFIG)
    assert {d.driver for d in config.devices.values()} >= {"sim.turntable", "sim.camera"}
    assert config.plans["sweep24"].views == 24


def test_every_example_config_validates():
    for path in sorted((REPO / "config").glob("*.toml")):
        load_config(path)


def test_good_config(tmp_path):
    config = load_config(write(tmp_path, GOOD))
    assert config.plans["sweep"].step_deg == 90.0
    assert config.storage.spool_dir.is_absolute()


def test_unknown_key_is_named_with_its_path(tmp_path):
    err = problems(tmp_path, GOOD.replace('driver = "sim.camera"', 'driver = "sim.camera"\nexposur_us = 5'))
    assert err.problems == [("devices.cam0.exposur_us", "unknown key")]
    assert str(tmp_path / "rig.toml") in str(err)


def test_unknown_top_level_section(tmp_path):
    err = problems(tmp_path, GOOD + "\n[zenohh]\nmode = 'peer'\n")
    assert err.problems == [("zenohh", "unknown key")]


def test_wrong_type_says_what_was_expected(tmp_path):
    err = problems(tmp_path, GOOD.replace("views = 4", 'views = "four"'))
    ((path, what),) = err.problems
    assert path == "plans.sweep.views"
    assert "integer" in what and "'four'" in what


def test_out_of_range_value(tmp_path):
    err = problems(
        tmp_path, GOOD.replace('driver = "sim.turntable"', 'driver = "sim.turntable"\nspeed_dps = -1')
    )
    ((path, what),) = err.problems
    assert path == "devices.turntable.speed_dps" and "greater than 0" in what


def test_missing_device_referenced_by_a_plan(tmp_path):
    err = problems(tmp_path, GOOD.replace('cameras = ["cam0"]', 'cameras = ["cam9"]'))
    ((path, what),) = err.problems
    assert path == "plans.sweep.cameras[0]"
    assert "cam9" in what and "cam0" in what


def test_missing_device_referenced_by_a_device(tmp_path):
    err = problems(tmp_path, GOOD.replace('stage = "turntable"', 'stage = "table"'))
    assert err.problems == [("devices.cam0.stage", "no device named 'table' in this rig")]


def test_device_of_the_wrong_role(tmp_path):
    err = problems(tmp_path, GOOD.replace('turntable = "turntable"', 'turntable = "cam0"'))
    ((path, what),) = err.problems
    assert path == "plans.sweep.turntable" and "is a camera, expected a turntable" in what


def test_unknown_driver(tmp_path):
    err = problems(tmp_path, GOOD.replace('"sim.turntable"', '"sim.turntabel"'))
    ((path, what),) = err.problems
    assert path == "devices.turntable.driver" and "unknown driver 'sim.turntabel'" in what


def test_missing_required_key(tmp_path):
    err = problems(tmp_path, GOOD.replace('id = "r1"', ""))
    assert ("rig.id", "Field required") in err.problems


def test_not_toml(tmp_path):
    err = problems(tmp_path, "[rig\nid = 1")
    ((path, what),) = err.problems
    assert "not valid TOML" in what


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_config(tmp_path / "nope.toml")


def test_cli_reports_config_errors_and_exits_non_zero(tmp_path):
    path = write(tmp_path, GOOD.replace('cameras = ["cam0"]', 'cameras = ["cam9"]'))
    proc = subprocess.run(
        [sys.executable, "-m", "agent", "check", "--config", str(path)],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )
    assert proc.returncode == 2
    assert f"{path}: plans.sweep.cameras[0]: no device named 'cam9'" in proc.stderr
    assert proc.stdout == ""  # nothing was probed


def test_cli_check_probes_devices(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "agent", "check", "--config", str(write(tmp_path, GOOD))],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "valid (rig r1, 2 devices, 1 plans)" in proc.stdout
    assert "turntable" in proc.stdout and "cam0" in proc.stdout and " ok " in proc.stdout


def test_frame_checksum_is_crc32c():
    from agent.codec import checksum

    assert checksum(b"123456789") == "e3069283"  # the CRC-32C check value
