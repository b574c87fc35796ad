"""Compound faults on real processes: an agent and a host recorder on loopback Zenoh (multicast
scouting off), a TCP relay between them that can cut the link, the recorder's output on a small tmpfs
that can fill up, and a wall clock the agent sees through libfaketime that can jump.

``Scenario(pair, point)`` injects two faults, overlapping, once the run has completed ``point`` steps
(first one begins, the second begins while the first holds, then the first ends, then the second) and
waits for the run to end. ``Scenario.run()`` returns an ``Outcome``: how the run ended, frames expected
/ recorded / duplicated and whether the rig was left safe. Used by tests/faults/ (a subset) and by
bench/fault_matrix.py (every pair at several points). Every wait is bounded.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tests.engine.e2e import RIG, Watcher, free_port, rig_toml, stop, stored_lines
from tests.support import REPO

FAULTS = (
    "kill_agent",
    "kill_recorder",
    "sigterm_agent",
    "spool_full",
    "host_disk_full",
    "link_cut",
    "device_disconnect",
    "clock_jump",
)
FAKETIME_LIB = next(
    iter(sorted(Path("/usr/lib").glob("*/faketime/libfaketime.so.1"))),
    Path("/usr/lib/faketime/libfaketime.so.1"),
)
VIEWS = 10
SPOOL_MB = 0.25  # room for two ~100 kB frames: a recorder away for three steps fills it
LAST_POINT = VIEWS - 4  # a fault begins with at least four steps left (one may be in flight)


class FaultSetupError(RuntimeError):
    """The machine cannot stage this fault (no mount, no libfaketime): skip, saying why."""


# -- a small filesystem that fills up ---------------------------------------------------------
def mount_tmpfs(path: Path, size_mb: int) -> None:
    if os.geteuid() != 0:
        raise FaultSetupError("mounting a small filesystem needs root")
    path.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_mb}m,mode=0755", "tmpfs", str(path)],
        capture_output=True,
        text=True,
        timeout=10,
    )
    if done.returncode != 0:
        raise FaultSetupError(f"cannot mount a tmpfs at {path}: {done.stderr.strip()}")


def unmount(path: Path) -> None:
    subprocess.run(["umount", "-l", str(path)], capture_output=True, timeout=10)


def fill_filesystem(folder: Path) -> Path:
    """Write a ballast file until the filesystem is full (ENOSPC); returns it."""
    ballast = folder / "ballast.bin"
    chunk = b"\xa5" * (64 * 1024)
    with open(ballast, "wb", buffering=0) as fh:
        for size in (len(chunk), 4096, 512):
            while True:
                try:
                    fh.write(chunk[:size])
                except OSError as exc:
                    if exc.errno != errno.ENOSPC:
                        raise
                    break
    return ballast


# -- a link that can be cut -------------------------------------------------------------------
class LinkRelay:
    """A TCP relay from ``listen_port`` to ``target_port`` on loopback; ``cut()`` drops every
    connection and refuses new ones until ``restore()``: a Zenoh link cut as a real socket sees it."""

    def __init__(self, target_port: int):
        self.target_port = target_port
        self.port = free_port()
        self._server = socket.create_server(("127.0.0.1", self.port))
        self._server.settimeout(0.2)
        self._conns: list[socket.socket] = []
        self._lock = threading.Lock()
        self._cut = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._accept, name="relay", daemon=True)
        self._thread.start()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                client, _ = self._server.accept()
            except (TimeoutError, OSError):
                continue
            if self._cut.is_set():
                client.close()
                continue
            try:
                upstream = socket.create_connection(("127.0.0.1", self.target_port), timeout=2)
            except OSError:
                client.close()
                continue
            with self._lock:
                self._conns += [client, upstream]
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    @staticmethod
    def _pipe(src: socket.socket, dst: socket.socket) -> None:
        src.settimeout(None)
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        for s in (src, dst):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def cut(self) -> None:
        self._cut.set()
        with self._lock:
            conns, self._conns = self._conns, []
        for s in conns:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()

    def restore(self) -> None:
        self._cut.clear()

    def close(self) -> None:
        self._stop.set()
        self.cut()
        self._server.close()
        self._thread.join(2)


# -- the outcome of one scenario --------------------------------------------------------------
@dataclass
class Outcome:
    pair: tuple[str, str]
    point: int
    outcome: str  # "completed", "faulted: <cause>" or "FAILED: <why>"
    expected: int
    recorded: int
    duplicated: int
    safe: bool
    seconds: float
    problems: list[str] = field(default_factory=list)  # anything else that went wrong (fails the row)

    @property
    def ok(self) -> bool:
        return (
            not self.problems
            and (
                self.outcome == "completed"
                and self.recorded == self.expected
                and self.duplicated == 0
                and self.safe
            )
            or (self.outcome.startswith("faulted: ") and self.duplicated == 0 and self.safe)
        )


class Scenario:
    """One fault pair at one point of a fresh run (a fresh folder, fresh processes)."""

    def __init__(self, tmp: Path, pair: tuple[str, str], point: int = 2, views: int = VIEWS):
        unknown = [f for f in pair if f not in FAULTS]
        if unknown:
            raise ValueError(f"unknown faults {unknown}; known: {', '.join(FAULTS)}")
        self.tmp, self.pair, self.point, self.views = Path(tmp), pair, point, views
        self.port = free_port()
        self.out = self.tmp / "hostdisk"
        self.clock_file = self.tmp / "clock"
        self.problems: list[str] = []
        self.agent: subprocess.Popen | None = None
        self.recorder: subprocess.Popen | None = None
        self.relay: LinkRelay | None = None
        self.watch: Watcher | None = None
        self.ballast: Path | None = None
        self.mounted = False
        self.run_id: str | None = None
        self.recorder_args: list[str] = []  # extra `host record` options
        vanish = f"vanish_at = [{point + 2}]" if "device_disconnect" in pair else ""
        self.rig = rig_toml(self.tmp, self.port, views=views, settle_s=0.15, spool_mb=SPOOL_MB)
        if vanish:
            text = self.rig.read_text().replace(
                'stage = "turntable"\n', f'stage = "turntable"\n{vanish}\n', 1
            )
            self.rig.write_text(text)

    # -- processes ----------------------------------------------------------------------------
    def _spawn(self, args: list[str], log: str, env: dict[str, str] | None = None) -> subprocess.Popen:
        return subprocess.Popen(
            [sys.executable, *args],
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=open(self.tmp / log, "a"),
            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
        )

    def start_agent(self) -> None:
        if self.agent is not None and self.agent.poll() is None:
            return
        env = {}
        if "clock_jump" in self.pair:
            env = {
                "LD_PRELOAD": str(FAKETIME_LIB),
                "FAKETIME_TIMESTAMP_FILE": str(self.clock_file),
                "FAKETIME_NO_CACHE": "1",
                "FAKETIME_DONT_FAKE_MONOTONIC": "1",  # a wall clock jump; monotonic time never jumps
            }
        self.agent = self._spawn(["-m", "agent", "run", "--config", str(self.rig)], "agent.log", env)

    def start_recorder(self) -> None:
        if self.recorder is not None and self.recorder.poll() is None:
            return
        args = ["-m", "host", "record", "--out", str(self.out), "--rig", RIG]
        args += ["--connect", f"tcp/127.0.0.1:{self.relay.port}", *self.recorder_args]
        self.recorder = self._spawn(args, "recorder.log")

    def status(self) -> dict[str, Any] | None:
        return self.watch.try_call("status") if self.watch else None

    def wait(self, predicate, timeout: float, what: str) -> Any:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            value = predicate()
            if value:
                return value
            time.sleep(0.05)
        raise TimeoutError(f"timed out after {timeout:g} s waiting for {what}")

    def _run_state(self) -> str | None:
        s = self.status()
        return ((s or {}).get("run") or {}).get("state")

    # -- faults -------------------------------------------------------------------------------
    def begin(self, fault: str) -> None:
        if fault in ("kill_agent", "sigterm_agent"):
            sig = signal.SIGKILL if fault == "kill_agent" else signal.SIGTERM
            alive = self.agent.poll() is None
            rc = stop(self.agent, sig, timeout=30)
            if fault == "sigterm_agent" and alive and rc != 0:
                self.problems.append(f"agent exit {rc} on SIGTERM")
        elif fault == "kill_recorder":
            stop(self.recorder, signal.SIGKILL)
        elif fault == "spool_full":  # the host vanishes (a clean stop would ack for a while yet); the
            stop(self.recorder, signal.SIGKILL)  # spool fills and suspends the run
            if self.agent.poll() is None:
                status = self.wait(
                    lambda: (
                        (s := self.status())
                        and ("spool full" in str(s.get("suspended_by")) or s["state"] == "idle")
                        and s
                    ),
                    60,
                    "the run to be suspended by a full spool",
                )
                if status["state"] == "idle":
                    self.problems.append("the spool never filled: the run ended first")
        elif fault == "host_disk_full":
            self.ballast = fill_filesystem(self.out)
            if self.recorder.poll() is None and self.agent.poll() is None:
                self.wait(lambda: (self.status() or {}).get("hosts") == 0, 30, "the host to withdraw")
        elif fault == "link_cut":
            self.relay.cut()
            if self.agent.poll() is None and self.recorder.poll() is None:
                self.wait(lambda: (self.status() or {}).get("hosts") == 0, 30, "the agent to lose the host")
            time.sleep(1.0)
        elif fault == "device_disconnect":
            pass  # the camera is configured to vanish at the next grab
        elif fault == "clock_jump":
            self.clock_file.write_text("+3600\n")  # an NTP step of one hour forward
        time.sleep(0.3)

    def end(self, fault: str) -> None:
        if fault in ("kill_agent", "sigterm_agent"):
            time.sleep(0.3)
            self.start_agent()
        elif fault in ("kill_recorder", "spool_full"):
            self.start_recorder()
        elif fault == "host_disk_full" and self.ballast is not None:
            self.ballast.unlink()
            self.ballast = None
        elif fault == "link_cut":
            self.relay.restore()
        elif fault == "clock_jump":
            self.clock_file.write_text("-1800\n")  # and back, past where it was (half an hour behind)

    # -- the scenario -------------------------------------------------------------------------
    def setup(self) -> None:
        if "clock_jump" in self.pair and not FAKETIME_LIB.exists():
            raise FaultSetupError(f"libfaketime not installed ({FAKETIME_LIB}); apt-get install faketime")
        self.clock_file.write_text("+0\n")
        mount_tmpfs(self.out, 8)
        self.mounted = True
        self.relay = LinkRelay(self.port)
        self.start_agent()
        self.watch = Watcher(self.port)
        self.wait(self.status, 30, "the agent to answer")
        self.start_recorder()
        self.wait(lambda: (self.status() or {}).get("hosts"), 30, "the agent to see the recorder")

    def teardown(self) -> None:
        """Stop everything; safe to call twice."""
        for proc in (self.agent, self.recorder):
            if proc is not None and proc.poll() is None:
                stop(proc, signal.SIGTERM, timeout=15)
        if self.watch is not None:
            self.watch.close()
            self.watch = None
        if self.relay is not None:
            self.relay.close()
            self.relay = None
        if self.mounted:
            unmount(self.out)
            self.mounted = False

    def run(self, timeout: float = 120.0) -> Outcome:
        t0 = time.monotonic()
        outcome, safe = "FAILED: not started", False
        try:
            if self.watch is None:
                self.setup()
            self.run_id = self.watch.call("start", {"plan": "sweep"})["run_id"]
            self.wait(lambda: self.watch.steps_done() >= self.point, 60, f"step {self.point}")
            first, second = self.pair
            self.begin(first)
            self.begin(second)
            self.end(first)
            self.end(second)
            outcome, safe = self.finish(t0 + timeout)
        except TimeoutError as exc:
            outcome = f"FAILED: {exc}"
        finally:
            final = self.status()
            for proc in (self.agent, self.recorder):  # stopped first, so nothing is written meanwhile
                if proc is not None and proc.poll() is None:
                    stop(proc, signal.SIGTERM, timeout=15)
            lines = stored_lines(self.out) if self.out.exists() else []  # before the tmpfs goes
            self.teardown()
        counts = Counter(line["frame_id"] for line in lines if line.get("run_id") == self.run_id)
        recorded = len(counts)
        duplicated = sum(n - 1 for n in counts.values())
        if final is None and not outcome.startswith("FAILED"):
            outcome = "FAILED: the agent did not answer at the end"
        return Outcome(
            pair=self.pair,
            point=self.point,
            outcome=outcome,
            expected=self.views,
            recorded=recorded,
            duplicated=duplicated,
            safe=safe,
            seconds=round(time.monotonic() - t0, 1),
            problems=self.problems,
        )

    def finish(self, deadline: float) -> tuple[str, bool]:
        """Wait for the run to end and every frame to be acknowledged; then stop the agent cleanly."""
        left = lambda: max(1.0, deadline - time.monotonic())  # noqa: E731
        state = self.wait(
            lambda: (s := self._run_state()) in ("completed", "faulted", "aborted") and s,
            left(),
            "the run to end",
        )
        status = self.status() or {}
        if state != "completed":
            run = status.get("run") or {}
            return f"{state}: {run.get('error_device')}: {run.get('error')}", self._safe(status)
        self.wait(lambda: ((self.status() or {}).get("spool") or {}).get("frames") == 0, left(), "acks")
        self.wait(lambda: self._recorded_complete(), left(), "the recorded run to be complete")
        return "completed", self._safe(self.status() or status)

    def _recorded_complete(self) -> bool:
        try:
            manifest = json.loads((self.out / RIG / self.run_id / "manifest.json").read_text())
        except (OSError, ValueError):
            return False
        return manifest.get("status") == "complete"

    @staticmethod
    def _safe(status: dict[str, Any]) -> bool:
        """Strobes dark and the agent idle: nothing left lit or moving."""
        devices = status.get("devices") or {}
        strobes_dark = all(not d.get("lit") for d in devices.values() if d.get("role") == "strobe")
        return bool(devices) and strobes_dark and status.get("state") == "idle"


def run_scenario(tmp: Path, pair: tuple[str, str], point: int = 2, timeout: float = 120.0) -> Outcome:
    tmp = Path(tmp)
    tmp.mkdir(parents=True, exist_ok=True)
    try:
        return Scenario(tmp, pair, point).run(timeout)
    finally:
        shutil.rmtree(tmp / "spool", ignore_errors=True)
