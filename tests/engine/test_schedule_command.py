"""Schedules are turned on and off by command (Zenoh here; HTTP uses the same command layer), and the
choice survives an agent restart."""

from __future__ import annotations

import pytest
import zenoh

from agent.bus import Keys, call, zenoh_config
from agent.config import load_config
from agent.daemon import Agent
from agent.errors import ArgumentError, BusError
from tests.support import free_port, sim_rig_toml

SCHEDULE = """
[plans.daily]
kind = "schedule"
plan = "sweep"
every_min = 30
window_start = "08:00"
window_end = "17:00"
autostart = false
"""


def test_schedule_on_off_by_command_and_kept_across_restart(tmp_path):
    port = free_port()
    config = load_config(sim_rig_toml(tmp_path, port, rig="sched", extra=SCHEDULE))
    keys = Keys("phenorig", "sched")
    agent = Agent(config)
    agent.start()
    session = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"], False))
    try:
        assert call(session, keys, "status")["schedules"]["daily"]["active"] is False
        on = call(session, keys, "schedule", {"name": "daily", "active": True})
        assert on["active"] is True and on["plan"] == "sweep"
        with pytest.raises(BusError, match="no schedule named 'sweep'"):
            call(session, keys, "schedule", {"name": "sweep", "active": True})
        with pytest.raises(BusError, match="active"):
            call(session, keys, "schedule", {"name": "daily"})
    finally:
        session.close()
        agent.shutdown()
    again = Agent(load_config(config.source))
    again.start()
    try:
        assert again.status()["schedules"]["daily"]["active"] is True
        again.router("schedule", {"name": "daily", "active": False})
        # starting a schedule by name turns it on (its size is 0: the plan it runs is sized when it runs)
        assert again.router("start", {"plan": "daily"})["active"] is True
        with pytest.raises(ArgumentError, match="every_min"):
            again.router("start", {"plan": "daily", "params": {"every_min": 0}})
    finally:
        again.shutdown()
