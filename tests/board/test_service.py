"""The systemd notify/watchdog protocol, driven over a real datagram socket as systemd would see it."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agent.service import Notifier
from tests.support import REPO, free_port, sim_rig_toml


def _manager_socket(path: Path) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(0.2)
    return sock


def _messages(sock: socket.socket, seconds: float) -> list[dict[str, str]]:
    """Every datagram received within ``seconds``, parsed as systemd parses them (KEY=value lines)."""
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            data = sock.recv(4096)
        except TimeoutError:
            continue
        out.append(dict(line.split("=", 1) for line in data.decode().splitlines() if "=" in line))
    return out


def _messages_until(sock: socket.socket, enough, seconds: float) -> list[dict[str, str]]:
    """Datagrams received until ``enough(messages)`` holds or ``seconds`` pass (an event, not a sleep)."""
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end and not enough(out):
        out += _messages(sock, min(0.2, max(0.0, end - time.monotonic())))
    return out


def test_outside_systemd_every_call_is_a_no_op():
    n = Notifier(environ={})
    assert not n.active
    assert n.ready() is False and n.ping(True) is False and n.stopping() is False


def test_ready_status_and_pings_only_while_healthy(tmp_path):
    sock = _manager_socket(tmp_path / "notify")
    n = Notifier(environ={"NOTIFY_SOCKET": str(tmp_path / "notify"), "WATCHDOG_USEC": "200000"})
    assert n.watchdog_s == pytest.approx(0.2)
    assert n.ready("daemon")
    first = _messages(sock, 0.3)[0]
    assert first["READY"] == "1" and first["STATUS"] == "daemon" and first["MAINPID"] == str(os.getpid())
    assert n.ping(True) and n.ping(True) is False  # at most one ping per half interval
    time.sleep(0.11)
    assert n.ping(True)
    assert [m.get("WATCHDOG") for m in _messages(sock, 0.3)] == ["1", "1"]
    time.sleep(0.11)
    assert n.ping(False, "status thread not running") is False
    msgs = _messages(sock, 0.3)
    assert msgs == [{"STATUS": "unhealthy: status thread not running"}]
    n.close()


def test_abstract_socket_and_watchdog_for_another_pid(tmp_path):
    name = f"phenorig-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(1.0)
    n = Notifier(environ={"NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"})
    assert n.watchdog_s is None  # the watchdog was asked of pid 1, not of us
    assert n.ready() and b"READY=1" in sock.recv(4096)
    bad = Notifier(environ={"NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": "soon"})
    assert bad.watchdog_s is None


@pytest.mark.slow
def test_agent_process_pings_and_a_hung_agent_is_caught(tmp_path):
    """The agent as systemd runs it: READY=1 once started, pings while alive; when its main loop hangs
    (SIGSTOP), the pings stop and the manager's watchdog fires within WatchdogSec, as systemd's would."""
    sock = _manager_socket(tmp_path / "notify")
    rig = sim_rig_toml(tmp_path, free_port(), rig="svc")
    watchdog_s = 2.0
    env = {
        **os.environ,
        "NOTIFY_SOCKET": str(tmp_path / "notify"),
        "WATCHDOG_USEC": str(int(watchdog_s * 1e6)),
        "PYTHONUNBUFFERED": "1",
    }
    proc = subprocess.Popen(
        [sys.executable, "-m", "agent", "run", "--config", str(rig)],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=open(tmp_path / "agent.log", "w"),
    )
    try:
        ready_at = None
        end = time.monotonic() + 60
        while ready_at is None and time.monotonic() < end and proc.poll() is None:
            if any(m.get("READY") == "1" for m in _messages(sock, 0.5)):
                ready_at = time.monotonic()
        assert ready_at is not None, (tmp_path / "agent.log").read_text()[-2000:]

        def three_pings(msgs):
            return sum(m.get("WATCHDOG") == "1" for m in msgs) >= 3

        pings = [m for m in _messages_until(sock, three_pings, 3 * watchdog_s) if m.get("WATCHDOG") == "1"]
        assert len(pings) >= 3  # six due in 3 intervals (one per half interval): half, for a loaded machine

        os.kill(proc.pid, signal.SIGSTOP)  # the whole agent hangs: no loop can ping
        last_ping = time.monotonic()
        fired = False
        while time.monotonic() - last_ping < 3 * watchdog_s:
            if any(m.get("WATCHDOG") == "1" for m in _messages(sock, 0.2)):
                last_ping = time.monotonic()
            if time.monotonic() - last_ping > watchdog_s:
                fired = True  # what systemd does now: SIGABRT, then SIGKILL, then Restart=on-failure
                os.kill(proc.pid, signal.SIGKILL)
                break
        assert fired, "pings kept arriving from a stopped agent"
        assert proc.wait(10) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGCONT)
            proc.terminate()
            proc.wait(20)


@pytest.mark.slow
def test_agent_stops_with_stopping_message(tmp_path):
    sock = _manager_socket(tmp_path / "notify")
    rig = sim_rig_toml(tmp_path, free_port(), rig="svcstop")
    env = {**os.environ, "NOTIFY_SOCKET": str(tmp_path / "notify"), "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "agent", "run", "--config", str(rig)],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end and not any(m.get("READY") == "1" for m in _messages(sock, 0.5)):
            assert proc.poll() is None
        proc.send_signal(signal.SIGTERM)

        def stopping(msgs):
            return any(m.get("STOPPING") == "1" for m in msgs)

        assert stopping(_messages_until(sock, stopping, 5.0))
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
