"""A board whose wall clock is wrong (no RTC, no NTP yet): the host records its offset frame by frame."""

from __future__ import annotations

import json
import os

import pytest

from host.runs import load_run
from tests.faults.harness import FAKETIME_LIB
from tests.support import free_port, sim_rig_toml, spawn


@pytest.mark.slow
@pytest.mark.skipif(not FAKETIME_LIB.exists(), reason="libfaketime not installed (Debian: faketime)")
def test_a_board_two_hours_behind_is_seen_in_every_frame(tmp_path, monkeypatch):
    rig = sim_rig_toml(tmp_path, free_port(), views=3, settle_s=0.05)
    out = tmp_path / "runs"
    recorder = spawn(
        ["-m", "host", "record", "--config", str(rig), "--out", str(out), "--runs", "1", "--timeout", "90"],
        tmp_path / "recorder.log",
    )
    try:
        # only the agent's process sees the wrong clock (as a Pi after a power cut); monotonic time is true
        clock = tmp_path / "clock"
        clock.write_text("-7200\n")
        fake = {
            "LD_PRELOAD": str(FAKETIME_LIB),
            "FAKETIME_TIMESTAMP_FILE": str(clock),
            "FAKETIME_NO_CACHE": "1",
            "FAKETIME_DONT_FAKE_MONOTONIC": "1",
        }
        for key, value in fake.items():
            monkeypatch.setenv(key, value)
        agent = spawn(
            ["-m", "agent", "run", "--config", str(rig), "sweep", "--wait-for-host", "30"],
            tmp_path / "agent.log",
        )
        for key in fake:
            os.environ.pop(key, None)
        agent.communicate(timeout=120)
        assert agent.returncode == 0, (tmp_path / "agent.log").read_text()[-3000:]
        rec_out, _ = recorder.communicate(timeout=60)
        assert recorder.returncode == 0, (tmp_path / "recorder.log").read_text()[-3000:]
    finally:
        if recorder.poll() is None:
            recorder.kill()
    run = load_run(json.loads(rec_out.strip().splitlines()[-1])["complete"])
    offsets = [f["clock_offset_ns"] / 1e9 for f in run.frames]
    assert len(offsets) == 3
    assert all(abs(o - 7200) < 60 for o in offsets), offsets  # the host is 2 h ahead of the board
