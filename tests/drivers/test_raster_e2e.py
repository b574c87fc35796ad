"""A gantry raster through the whole agent: GRBL driver -> GRBL emulator, sim camera on the gantry,
real Zenoh on loopback. Every frame's metadata pose must be the confirmed position of its step."""

from __future__ import annotations

import json
import socket
import tomllib
import uuid
from pathlib import Path

import pytest
import zenoh

from agent.__main__ import main as agent_main
from agent.bus import call, zenoh_config
from agent.config import parse_config
from agent.daemon import Agent
from agent.drivers.fake_firmware import board
from tests.drivers.conftest import eventually

RIG = Path(__file__).resolve().parents[2] / "config" / "gantry_grbl.toml"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def emulated_rig(tmp_path: Path, gantry_url: str, port: int) -> dict:
    """``config/gantry_grbl.toml`` with the emulator in place of /dev/ttyUSB0 (its documented test variant)."""
    data = tomllib.loads(RIG.read_text())
    data["zenoh"]["listen"] = [f"tcp/127.0.0.1:{port}"]
    data["storage"] = {
        "spool_dir": str(tmp_path / "spool"),
        "journal_dir": str(tmp_path / "journal"),
        "spool_max_mb": 200,
    }
    data["devices"]["gantry"].update(
        port=gantry_url,
        time_scale=0.01,
        status_poll_s=0.01,
        status_timeout_s=0.5,
        reply_timeout_s=1.0,
        banner_timeout_s=1.0,
        timeout_margin_s=2.0,
    )
    data["devices"]["cam0"].update(width=96, height=72, scene="tuber")
    data["plans"]["raster3x3"]["settle_s"] = 0.0
    return data


@pytest.fixture
def gantry_url() -> str:
    return f"grblsim://e2e{uuid.uuid4().hex[:8]}?time_scale=0.01"


def test_raster_runs_end_to_end_with_confirmed_poses(tmp_path, gantry_url):
    port = free_port()
    config = parse_config(emulated_rig(tmp_path, gantry_url, port), source=str(RIG))
    plan = config.plans["raster3x3"]
    agent = Agent(config)
    agent.start()
    client = zenoh.open(zenoh_config("peer", connect=[f"tcp/127.0.0.1:{port}"]))
    metas: list[dict] = []
    sub = client.declare_subscriber(
        agent.keys.frames(), lambda s: metas.append(json.loads(s.attachment.to_bytes()))
    )
    try:
        emu = board(gantry_url)
        eventually(lambda: _answers(client, agent), 10.0, "the agent to answer on the bus")
        pose = call(client, agent.keys, "home", {"device": "gantry"}, timeout=10.0)
        assert pose["confirmed"] and emu.homed
        call(client, agent.keys, "start", {"plan": "raster3x3"}, timeout=10.0)
        run = agent.engine.wait(60.0)
        assert run.state.value == "completed", run.error
        targets = plan.target_list()
        eventually(lambda: len(metas) >= len(targets), 10.0, "every frame on the bus")
        spooled = [m for m, _ in agent.spool.pending(run.run_id)]
        assert len(spooled) == len(targets)
        for source in (spooled, metas):
            by_step = {m["step"]: m for m in source}
            assert sorted(by_step) == list(range(len(targets)))
            for step, (x, y, z) in enumerate(targets):
                p = by_step[step]["pose"]
                assert p["confirmed"] is True, p
                assert (p["x_mm"], p["y_mm"], p["z_mm"]) == pytest.approx((x, y, z), abs=0.01)
        # the confirmation came from the firmware: each G1 was drained with G4 P0 and the emulator was there
        moves = [c for c in emu.commands if c.startswith("G53 G1")]
        assert len(moves) == len(targets)
        # return_home at the end: the machine is homed at the + end again
        assert emu.homed and emu.state == "Idle"
    finally:
        sub.undeclare()
        client.close()
        agent.shutdown()


def _answers(client: zenoh.Session, agent: Agent) -> bool:
    try:
        call(client, agent.keys, "status", {}, timeout=1.0)
        return True
    except Exception:
        return False


def test_check_reports_port_firmware_state_position(tmp_path, gantry_url, capsys):
    data = emulated_rig(tmp_path, gantry_url, free_port())
    lines = RIG.read_text().replace('port = "/dev/ttyUSB0"', f'port = "{gantry_url}"\ntime_scale = 0.01')
    rig = tmp_path / "rig.toml"
    rig.write_text(lines.replace("tcp/0.0.0.0:7447", data["zenoh"]["listen"][0]))
    assert agent_main(["check", "--config", str(rig)]) == 0
    out = capsys.readouterr().out
    line = next(row for row in out.splitlines() if row.strip().startswith("gantry"))
    info = json.loads(line[line.index("{") :])
    assert info["port"] == gantry_url and info["firmware"] == "Grbl 1.1h.20190825"
    assert info["state"] == "Alarm" and len(info["position_mm"]) == 3  # powered up, not homed yet


def test_raster_on_the_mcu_gantry(tmp_path):
    """The same rig with the PhenoRig MCU gantry in place of GRBL: the plan does not change."""
    port = free_port()
    url = f"mcusim://e2e{uuid.uuid4().hex[:8]}?board=gantry&time_scale=0.01"
    data = emulated_rig(tmp_path, "unused", port)
    data["devices"]["gantry"] = {
        "driver": "mcu.gantry",
        "port": url,
        "travel_mm": [500.0, 500.0, 200.0],
        "time_scale": 0.01,
        "status_poll_s": 0.01,
        "reply_timeout_s": 0.5,
        "timeout_margin_s": 2.0,
    }
    config = parse_config(data, source=str(RIG))
    agent = Agent(config)
    agent.start()
    try:
        agent.home("gantry")
        run = agent.engine.start("raster3x3", config.plans["raster3x3"])
        agent.engine.wait(60.0)
        assert run.state.value == "completed", run.error
        metas = sorted((m for m, _ in agent.spool.pending(run.run_id)), key=lambda m: m["step"])
        targets = config.plans["raster3x3"].target_list()
        assert [(m["pose"]["x_mm"], m["pose"]["y_mm"], m["pose"]["z_mm"]) for m in metas] == [
            pytest.approx(t, abs=0.01) for t in targets
        ]
        assert all(m["pose"]["confirmed"] for m in metas)
        assert board(url).requests.count("MOVE") == len(targets)
    finally:
        agent.shutdown()
