"""Helpers shared by the tests: free loopback ports, polling with a deadline (never fixed sleeps),
real agent/host processes, and a small fast simulated rig."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout: float = 10.0, what: str = "a condition", interval: float = 0.01):
    """Poll ``predicate`` until it returns something true; fail with ``what`` after ``timeout`` s."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def spawn(args: list[str], log: Path) -> subprocess.Popen:
    """``python ARGS`` from the repo root, stdout piped, stderr appended to ``log``."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, *args], cwd=REPO, stdout=subprocess.PIPE, stderr=open(log, "a"), text=True, env=env
    )


def sim_rig_toml(
    tmp: Path,
    port: int,
    *,
    rig: str = "simtest",
    views: int = 6,
    settle_s: float = 0.0,
    width: int = 320,
    height: int = 180,
    spool_mb: float = 200,
    status_period_s: float | None = None,
    turntable_extra: str = "",
    extra: str = "",
) -> Path:
    """The devices of config/sim.toml, small and fast, listening on ``port``; written to tmp/rig.toml."""
    publish = f"[publish]\nstatus_period_s = {status_period_s}\n" if status_period_s else ""
    text = f"""
[rig]
id = "{rig}"

[zenoh]
listen = ["tcp/127.0.0.1:{port}"]
multicast_scouting = false

{publish}
[storage]
spool_dir = "spool"
journal_dir = "journal"
spool_max_mb = {spool_mb}

[logging]
format = "json"

[devices.turntable]
driver = "sim.turntable"
speed_dps = 3600.0
settle_s = 0.0
{turntable_extra}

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
settle_s = {settle_s}
cameras = ["cam0"]
strobe = "strobe"
{extra}
"""
    path = tmp / "rig.toml"
    path.write_text(text)
    return path
