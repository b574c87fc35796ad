"""One recorder, four simulated agents at once (each its own rig, port and spool): every rig's run
recorded apart from the others, every frame stored once, nothing lost."""

from __future__ import annotations

import json

import pytest

from agent.bus import Keys, call, open_session
from agent.config import ZenohSection
from agent.errors import BusError
from tests.support import free_port, sim_rig_toml, spawn, wait_for

RIGS = ("station-a", "station-b", "station-c", "station-d")
VIEWS = 4

pytestmark = pytest.mark.slow


def _stop(proc) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait(10)


def _answers(session, rig: str) -> bool:
    try:
        return bool(call(session, Keys("phenorig", rig), "status", {}, timeout=2))
    except BusError:
        return False


def _spooled(session, rig: str) -> int:
    return call(session, Keys("phenorig", rig), "status", {}, timeout=5)["spool"]["frames"]


def test_four_agents_into_one_recorder_with_zero_loss(tmp_path):
    out = tmp_path / "runs"
    ports, configs = [], []
    for rig in RIGS:
        folder = tmp_path / rig
        folder.mkdir()
        ports.append(free_port())
        configs.append(sim_rig_toml(folder, ports[-1], rig=rig, views=VIEWS, width=160, height=90))
    connect = [a for p in ports for a in ("--connect", f"tcp/127.0.0.1:{p}")]
    recorder = spawn(
        ["-m", "host", "record", "--out", str(out), *connect, "--runs", str(len(RIGS)), "--timeout", "150"],
        tmp_path / "recorder.log",
    )
    agents = [spawn(["-m", "agent", "run", "--config", str(c)], c.parent / "agent.log") for c in configs]
    endpoints = [f"tcp/127.0.0.1:{p}" for p in ports]
    session = open_session(ZenohSection(mode="peer", connect=endpoints, listen=[], multicast_scouting=False))
    try:
        for rig in RIGS:
            wait_for(lambda rig=rig: _answers(session, rig), 60, f"agent {rig} to answer")
        for rig in RIGS:  # all four at once: their frames reach the recorder interleaved
            call(session, Keys("phenorig", rig), "start", {"plan": "sweep"}, timeout=10)
        stdout, _ = recorder.communicate(timeout=180)
        assert recorder.returncode == 0, (tmp_path / "recorder.log").read_text()[-3000:]
        for rig in RIGS:  # every agent's spool drains: each frame acknowledged by the one recorder
            wait_for(lambda rig=rig: _spooled(session, rig) == 0, 30, f"{rig}'s spool to drain")
    finally:
        session.close()
        for proc in (recorder, *agents):
            _stop(proc)
    completed = [json.loads(line)["complete"] for line in stdout.splitlines() if line.startswith("{")]
    assert len(completed) == len(RIGS)
    for rig in RIGS:
        (run_dir,) = list((out / rig).iterdir())  # each rig's run in its own folder
        manifest = json.loads((run_dir / "manifest.json").read_text())
        assert manifest["status"] == "complete" and manifest["rig"] == rig
        assert manifest["expected_frames"] == manifest["received_frames"] == VIEWS
        lines = [json.loads(x) for x in (run_dir / "frames.jsonl").read_text().splitlines()]
        assert {x["rig"] for x in lines} == {rig}
        assert len({x["frame_id"] for x in lines}) == len(lines) == VIEWS  # once each, none lost
        assert all((run_dir / x["file"]).stat().st_size > 0 for x in lines)
