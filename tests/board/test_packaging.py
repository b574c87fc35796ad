"""What a board installs: example rigs shipped in the wheel, `agent init`, and Zenoh without /dev/shm."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile

import pytest

from agent.__main__ import main
from agent.bus import shm_usable, zenoh_config
from agent.config import example_configs, load_config
from tests.support import REPO


def test_examples_are_the_config_folder():
    assert set(example_configs()) == {p.stem for p in (REPO / "config").glob("*.toml")}


def test_init_writes_an_example_that_validates(tmp_path, capsys):
    out = tmp_path / "rigs" / "my_rig.toml"
    assert main(["init", "turntable_pi", "--out", str(out)]) == 0
    assert load_config(out).rig.id
    assert main(["init", "turntable_pi", "--out", str(out)]) == 2  # never overwrites silently
    assert "exists already" in capsys.readouterr().err
    assert main(["init", "turntable_pi", "--out", str(out), "--force"]) == 0


def test_init_unknown_example_is_one_clear_line(capsys):
    assert main(["init", "x" * 5000]) == 2
    err = capsys.readouterr().err
    assert "no example rig of that name" in err and len(err) < 600


def test_init_list(capsys):
    assert main(["init", "--list"]) == 0
    listed = capsys.readouterr().out
    assert all(name in listed for name in example_configs())


def test_zenoh_shared_memory_off_without_a_writable_shm(tmp_path, monkeypatch):
    assert shm_usable(str(tmp_path)) and not shm_usable(str(tmp_path / "missing"))
    monkeypatch.setattr("agent.bus.shm_usable", lambda: False)
    conf = zenoh_config("peer", [], [], False)
    assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False


@pytest.mark.slow
def test_wheel_ships_the_example_rigs(tmp_path):
    res = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(tmp_path), str(REPO)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    (wheel,) = tmp_path.glob("phenorig-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {f"agent/examples/{p.name}" for p in (REPO / "config").glob("*.toml")} <= names
