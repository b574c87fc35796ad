"""A simulated rig with the phone page enabled, started once for the web tests.

Tiny settle times and a 320x180 camera make a run take about a second; ports are picked free."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest

from agent.config import load_config
from agent.daemon import Agent
from tests.support import free_port, wait_for

RIG = """
[rig]
id = "webtest"

[zenoh]
mode = "peer"
listen = ["tcp/127.0.0.1:{zenoh_port}"]
multicast_scouting = false

[publish]
status_period_s = 0.25
preview_max_fps = 10

[storage]
spool_dir = "{tmp}/spool"
journal_dir = "{tmp}/journal"
spool_max_mb = 500

[web]
enabled = true
host = "127.0.0.1"
port = 0
trigger_rate_per_min = 6000
motion_rate_per_min = 6000

[devices.turntable]
driver = "sim.turntable"
speed_dps = 720.0
settle_s = 0.0
time_scale = 0.05

[devices.cam0]
driver = "sim.camera"
scene = "tuber"
seed = 1
stage = "turntable"
width = 320
height = 180

[devices.strobe]
driver = "sim.strobe"

[devices.gantry]
driver = "sim.gantry"
travel_mm = [500.0, 500.0, 200.0]
speed_mm_s = 2000.0
settle_s = 0.0
time_scale = 0.05

[plans.sweep]
kind = "turntable_sweep"
description = "12 quick views"
turntable = "turntable"
views = 12
settle_s = 0.0
cameras = ["cam0"]

[plans.slow]
kind = "turntable_sweep"
description = "a run long enough to abort"
turntable = "turntable"
views = 200
settle_s = 0.1
cameras = ["cam0"]
"""


def write_rig(tmp: Path) -> Path:
    text = RIG.format(zenoh_port=free_port(), tmp=tmp)
    path = tmp / "rig.toml"
    path.write_text(text, encoding="utf-8")
    return path


def wait_until(predicate, timeout: float = 10.0, period: float = 0.05):
    return wait_for(predicate, timeout, "a condition", period)


@pytest.fixture(scope="session")
def rig_agent(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("webrig")
    agent = Agent(load_config(write_rig(tmp)))
    agent.start()
    try:
        yield agent
    finally:
        agent.shutdown()


@pytest.fixture(scope="session")
def web(rig_agent):
    return rig_agent.web


@pytest.fixture()
def client(web):
    """An authorised HTTP client on the real server (bearer token)."""
    with httpx.Client(base_url=web.url, headers={"Authorization": f"Bearer {web.token}"}, timeout=20) as c:
        yield c


@pytest.fixture()
def anon(web):
    with httpx.Client(base_url=web.url, timeout=20) as c:
        yield c


@pytest.fixture()
def idle(rig_agent):
    """Wait until no run is active (a previous test may have left one finishing)."""
    engine = rig_agent.engine
    if engine.busy():
        try:
            engine.abort("test cleanup")
        except Exception:
            pass
    wait_until(lambda: not engine.busy(), timeout=15)
    return rig_agent
