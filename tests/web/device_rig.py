"""A gantry rig on the GRBL 1.1 emulator behind a real pty (no DTR reset), with the phone page on, for
the device-command tests. ``grbl_rig()`` yields the started agent and the emulator."""

from __future__ import annotations

import contextlib
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from agent.config import load_config
from agent.daemon import Agent
from agent.drivers.fake_firmware import forget_boards
from agent.drivers.fake_firmware.grbl import GrblBoard
from agent.drivers.fake_firmware.pty import PtyBridge
from tests.support import free_port

RIG = """
[rig]
id = "grblweb"

[zenoh]
mode = "peer"
listen = ["tcp/127.0.0.1:{zenoh_port}"]
multicast_scouting = false

[publish]
status_period_s = 0.25

[storage]
spool_dir = "{tmp}/spool"
journal_dir = "{tmp}/journal"

[web]
enabled = true
host = "127.0.0.1"
port = 0
motion_rate_per_min = 6000

[devices.gantry]
driver = "grbl.gantry"
port = "{tty}"
max_travel_mm = [600.0, 400.0, 150.0]
time_scale = 0.01
status_poll_s = 0.01
status_timeout_s = 0.5
banner_timeout_s = 0.6
feed_mm_min = 6000.0

[devices.cam0]
driver = "sim.camera"
scene = "tuber"
stage = "gantry"
width = 160
height = 90

[plans.raster]
kind = "gantry_raster"
description = "3 x 2 targets over the canopy"
gantry = "gantry"
origin = [50.0, 50.0, 20.0]
spacing = [100.0, 100.0]
counts = [3, 2]
settle_s = 0.0
cameras = ["cam0"]

[plans.long]
kind = "gantry_raster"
description = "a raster long enough to send commands during it"
gantry = "gantry"
origin = [10.0, 10.0, 20.0]
spacing = [5.0, 5.0]
counts = [40, 40]
settle_s = 0.05
cameras = ["cam0"]
"""


@contextlib.contextmanager
def grbl_rig(tmp: Path) -> Iterator[tuple[Agent, Any, Path]]:
    with PtyBridge("grblsim", f"web{uuid.uuid4().hex[:6]}", GrblBoard, time_scale=0.01) as bridge:
        path = tmp / "rig.toml"
        path.write_text(RIG.format(zenoh_port=free_port(), tmp=tmp, tty=bridge.path), encoding="utf-8")
        agent = Agent(load_config(path))
        agent.start()
        try:
            yield agent, bridge.board, path
        finally:
            agent.shutdown()
            forget_boards()
