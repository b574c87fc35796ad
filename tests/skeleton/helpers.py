"""Helpers for tests that run the agent and the host as real processes on loopback Zenoh."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def sim_rig_toml(tmp: Path, port: int, views: int = 6, width: int = 320, height: int = 180,
                 rig: str = "simtest", extra: str = "") -> Path:
    """A small, fast simulated rig (same devices as config/sim.toml) in a temp folder."""
    text = f"""
[rig]
id = "{rig}"

[zenoh]
listen = ["tcp/127.0.0.1:{port}"]
multicast_scouting = false

[storage]
spool_dir = "spool"
journal_dir = "journal"
spool_max_mb = 200

[logging]
format = "json"

[devices.turntable]
driver = "sim.turntable"
speed_dps = 720.0
settle_s = 0.0

[devices.cam0]
driver = "sim.camera"
scene = "tuber"
seed = 3
stage = "turntable"
width = {width}
height = {height}

[devices.strobe]
driver = "sim.strobe"

[plans.sweep]
kind = "turntable_sweep"
turntable = "turntable"
views = {views}
settle_s = 0.0
cameras = ["cam0"]
strobe = "strobe"
{extra}
"""
    path = tmp / "rig.toml"
    path.write_text(text)
    return path


def spawn(args: list[str], log: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, *args], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=open(log, "w"), text=True, env=env)


def wait_for(predicate, timeout: float, what: str, interval: float = 0.05):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
