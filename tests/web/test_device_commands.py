"""Device commands through every door on a GRBL rig (emulator behind a pty): HTTP routes generated from
the drivers' specs and in the OpenAPI schema, the Zenoh key ``cmd/device/<dev>/<cmd>``, status, the CLI;
bad input refused with one line; commands refused while a run moves the device."""

from __future__ import annotations

import subprocess
import sys

import httpx
import pytest
import zenoh

from agent.bus import Keys, call, zenoh_config
from agent.errors import BusError

from .conftest import wait_until
from .device_rig import grbl_rig

NAMES = {"recover", "unlock", "home", "jog", "jog_cancel", "feed_hold", "resume"}


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    with grbl_rig(tmp_path_factory.mktemp("grblweb")) as (agent, emu, path):
        agent.devices["gantry"].home()
        yield agent, emu, path


@pytest.fixture()
def http(rig):
    web = rig[0].web
    with httpx.Client(base_url=web.url, headers={"Authorization": f"Bearer {web.token}"}, timeout=30) as c:
        yield c


@pytest.fixture(scope="module")
def bus(rig):
    agent = rig[0]
    session = zenoh.open(zenoh_config("peer", [], list(agent.config.zenoh.listen), False))
    yield session, Keys(agent.config.zenoh.prefix, agent.config.rig.id)
    session.close()


def test_openapi_lists_each_device_command_with_its_argument_model(http):
    schema = http.get("/api/openapi.json").json()
    paths = {p for p in schema["paths"] if p.startswith("/api/devices/gantry/commands/")}
    assert paths == {f"/api/devices/gantry/commands/{n}" for n in NAMES}
    jog = schema["paths"]["/api/devices/gantry/commands/jog"]["post"]
    assert jog["tags"] == ["device commands"]
    ref = jog["requestBody"]["content"]["application/json"]["schema"]["anyOf"][0]["$ref"]
    props = schema["components"]["schemas"][ref.rsplit("/", 1)[1]]["properties"]
    assert props["dx"]["maximum"] == 5000 and props["dx"]["minimum"] == -5000


def test_status_lists_the_commands_and_the_alarm_fields(http):
    gantry = http.get("/api/status").json()["devices"]["gantry"]
    assert set(gantry["commands"]) == NAMES
    assert gantry["alarm"] is None and gantry["clear_with"] == []


def test_jog_over_http_moves_and_is_logged_with_who_sent_it(rig, http):
    agent, emu, _ = rig
    before = agent.devices["gantry"].position()
    r = http.post("/api/devices/gantry/commands/jog", json={"dx": -10.0, "dy": -5.0})
    assert r.status_code == 200, r.text
    gantry = agent.devices["gantry"]
    wait_until(lambda: emu.state == "Idle" and gantry.position()[0] < before[0] - 9.9, timeout=5)
    after = gantry.position()
    assert after[0] == pytest.approx(before[0] - 10, abs=0.01) and after[1] == pytest.approx(
        before[1] - 5, abs=0.01
    )
    event = [e for e in agent.events if e.get("type") == "device_command"][-1]
    assert event["command"] == "jog" and event["by"].startswith("http 127.0.0.1 bearer token ")
    assert agent.web.token not in event["by"]  # a fingerprint, never the secret


@pytest.mark.parametrize(
    "body, where",
    [
        ({"dx": "5"}, "dx"),  # no str -> number
        ({"dx": True}, "dx"),  # no bool -> number
        ({"dx": 1e6}, "dx"),  # physical range
        ({"dx": 1.0, "speed": 3}, "speed"),  # unknown key
        ({}, "not all zero"),
    ],
)
def test_bad_jog_arguments_are_refused_with_one_line(rig, http, body, where):
    emu = rig[1]
    commands = len(emu.commands)
    r = http.post("/api/devices/gantry/commands/jog", json=body)
    assert r.status_code == 422
    assert where in r.json()["message"] and "\n" not in r.json()["message"]
    assert len(emu.commands) == commands  # nothing reached the board


def test_nan_is_refused_at_the_zenoh_door(rig, bus):
    session, keys = bus
    emu = rig[1]
    commands = len(emu.commands)
    replies = session.get(keys.cmd("device/gantry/jog"), payload=b'{"dx": NaN}', timeout=5.0)
    errors = [r.err.payload.to_bytes().decode() for r in replies if r.err is not None]
    assert errors and "dx" in errors[0] and "finite" in errors[0]
    assert len(emu.commands) == commands


def test_zenoh_door(rig, bus):
    session, keys = bus
    result = call(session, keys, "device/gantry/feed_hold")
    assert result["command"] == "feed_hold"
    call(session, keys, "device/gantry/resume")
    with pytest.raises(BusError, match="unknown argument"):
        call(session, keys, "device/gantry/jog", {"dx": 1.0, "bogus": 1})
    with pytest.raises(BusError, match="its commands: feed_hold, home, jog"):
        call(session, keys, "device/gantry/fly")
    with pytest.raises(BusError, match="no device named 'nope'"):
        call(session, keys, "device/nope/recover")
    event = [e for e in rig[0].events if e.get("type") == "device_command"][-1]
    assert event["by"] == "zenoh" and event["command"] == "resume"


def test_commands_refused_while_a_run_moves_the_device(rig, http):
    agent = rig[0]
    run = agent.engine.start("long", agent.config.plans["long"])
    try:
        wait_until(lambda: run.state.value == "running", timeout=10)
        r = http.post("/api/devices/gantry/commands/jog", json={"dx": 1.0})
        assert r.status_code == 409
        assert f"while run {run.run_id}" in r.json()["message"] and "moves it" in r.json()["message"]
        assert http.post("/api/devices/gantry/commands/recover").status_code == 409
    finally:
        agent.engine.abort("test done")
        wait_until(lambda: not agent.engine.busy(), timeout=15)


def test_unlock_refused_by_the_config_names_the_reason(http):
    r = http.post("/api/devices/gantry/commands/unlock")
    assert r.status_code == 400 and "allow_unlock = false" in r.json()["message"]


def test_cli_lists_each_devices_commands(rig):
    path = rig[2]
    out = subprocess.run(
        [sys.executable, "-m", "agent", "commands", "--config", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    for name in NAMES:
        assert f"  {name} " in out.stdout
    assert "zenoh phenorig/grblweb/cmd/device/gantry/recover" in out.stdout
    assert "cam0 (sim.camera): no commands" in out.stdout
