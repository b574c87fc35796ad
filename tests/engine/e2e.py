"""Helpers for end-to-end engine tests: real agent and recorder processes on loopback Zenoh."""

from __future__ import annotations

import json
import signal
import subprocess
import threading
from pathlib import Path
from typing import Any

import zenoh

from agent.bus import Keys, call, zenoh_config
from tests.support import REPO, free_port, sim_rig_toml, spawn, wait_for  # noqa: F401

RIG = "enginetest"
KEYS = Keys("phenorig", RIG)


def rig_toml(
    tmp: Path,
    port: int,
    views: int = 8,
    settle_s: float = 0.05,
    spool_mb: float = 200,
    turntable_extra: str = "",
    extra: str = "",
) -> Path:
    return sim_rig_toml(
        tmp,
        port,
        rig=RIG,
        views=views,
        settle_s=settle_s,
        spool_mb=spool_mb,
        status_period_s=0.2,
        turntable_extra=turntable_extra,
        extra=extra,
    )


def agent(rig: Path, *args: str) -> subprocess.Popen:
    return spawn(["-m", "agent", "run", "--config", str(rig), *args], rig.parent / "agent.log")


def recorder(rig: Path, out: Path, runs: int = 1, timeout: float = 90) -> subprocess.Popen:
    return spawn(
        [
            "-m",
            "host",
            "record",
            "--config",
            str(rig),
            "--out",
            str(out),
            "--runs",
            str(runs),
            "--timeout",
            str(timeout),
        ],
        rig.parent / "recorder.log",
    )


def stop(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 20) -> int | None:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            return proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait(5)
    return proc.returncode


class Watcher:
    """A plain Zenoh session in the test: collects the agent's events and answers commands."""

    def __init__(self, port: int):
        self.session = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"], False))
        self.events: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        self._sub = self.session.declare_subscriber(KEYS.events, self._on_event)

    def _on_event(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.events.append(json.loads(sample.payload.to_bytes()))

    def of(self, kind: str, run_id: str | None = None) -> list[dict[str, Any]]:
        with self._lock:
            return [
                e for e in self.events if e.get("type") == kind and (run_id is None or e["run_id"] == run_id)
            ]

    def fault_event(self, run_id: str, timeout: float = 10.0) -> dict[str, Any]:
        """The run's single ``faulted`` state event (a status query can answer before it arrives)."""

        def faults():
            return [e for e in self.of("state", run_id) if e["to"] == "faulted"]

        wait_for(faults, timeout, "the fault event")
        [fault] = faults()
        return fault

    def steps_done(self) -> int:
        steps = self.of("step")
        return max((e["step"] for e in steps), default=-1) + 1

    def call(self, command: str, args: dict | None = None, timeout: float = 3.0) -> Any:
        return call(self.session, KEYS, command, args, timeout=timeout)

    def try_call(self, command: str, args: dict | None = None) -> Any:
        try:
            return self.call(command, args, timeout=1.0)
        except Exception:
            return None

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def stored_lines(out: Path) -> list[dict[str, Any]]:
    """Every frames.jsonl line the recorder wrote (all runs)."""
    lines = []
    for index in out.glob(f"{RIG}/*/frames.jsonl"):
        for line in index.read_text().splitlines():
            if line.strip():
                try:
                    lines.append(json.loads(line))
                except ValueError:
                    pass
    return lines


def completed_run_dir(proc_out: str) -> Path:
    lines = [json.loads(x) for x in proc_out.strip().splitlines() if x.startswith("{")]
    return Path([x["complete"] for x in lines if "complete" in x][-1])


def assert_complete_once(run_dir: Path, n: int) -> dict[str, Any]:
    from host.runs import load_run

    run = load_run(run_dir)
    m = run.manifest
    ids = [f["frame_id"] for f in run.frames]
    assert len(ids) == len(set(ids)), "a frame was stored twice"
    assert sorted(f["step"] for f in run.frames) == list(range(n)), "a step is missing"
    assert m["status"] == "complete" and m["expected_frames"] == m["received_frames"] == n
    files = sorted(p.name for p in (run_dir / "frames").iterdir())
    assert len(files) == n and not [f for f in files if f.endswith(".tmp")]
    return m


def gantry_rig_toml(tmp: Path, port: int, grbl_url: str, counts: tuple[int, int] = (3, 2)) -> Path:
    """A gantry rig: the GRBL driver on the GRBL 1.1 emulator (fake firmware), a sim camera it carries."""
    text = f"""
[rig]
id = "{RIG}"

[zenoh]
listen = ["tcp/127.0.0.1:{port}"]
multicast_scouting = false

[storage]
spool_dir = "spool"
journal_dir = "journal"

[logging]
format = "json"

[devices.gantry]
driver = "grbl.gantry"
port = "{grbl_url}"
max_travel_mm = [600.0, 400.0, 150.0]
time_scale = 0.01
status_poll_s = 0.01
feed_mm_min = 6000.0

[devices.cam0]
driver = "sim.camera"
scene = "tuber"
stage = "gantry"
width = 160
height = 90

[devices.strobe]
driver = "sim.strobe"

[plans.raster]
kind = "gantry_raster"
gantry = "gantry"
origin = [50.0, 50.0, 20.0]
spacing = [100.0, 100.0]
counts = [{counts[0]}, {counts[1]}]
settle_s = 0.0
cameras = ["cam0"]
strobe = "strobe"
"""
    path = tmp / "rig.toml"
    path.write_text(text)
    return path
