"""A real ``python -m agent run`` process: a start-up that fails half-way (devices and Zenoh already
open) ends through the shutdown path with one line and its exit code, and SIGTERM always ends it."""

from __future__ import annotations

import signal
import socket
import subprocess

from tests.support import free_port, sim_rig_toml, spawn, wait_for


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait(10)


def _run_to_exit(tmp_path, rig) -> tuple[int, str]:
    """Run the agent daemon on ``rig`` until it exits by itself (at most 60 s): (exit code, its log)."""
    log = tmp_path / "agent.log"
    proc = spawn(["-m", "agent", "run", "--config", str(rig)], log)
    try:
        rc = proc.wait(60)
    finally:
        _stop(proc)
    return rc, log.read_text()


def test_a_start_up_failure_after_zenoh_is_open_exits_instead_of_hanging(tmp_path):
    with socket.socket() as taken:  # the web port is in use: the web server fails after Zenoh opened
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        web_port = taken.getsockname()[1]
        rig = sim_rig_toml(tmp_path, free_port(), extra=f"\n[web]\nenabled = true\nport = {web_port}\n")
        rc, text = _run_to_exit(tmp_path, rig)
    assert rc == 3, text[-2000:]
    assert "Traceback" not in text
    errors = [line for line in text.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and "web server cannot listen" in errors[0], text[-2000:]
    assert "agent stopped" in text  # went through shutdown(): devices safe, session closed


def test_sigterm_ends_the_daemon(tmp_path):
    rig = sim_rig_toml(tmp_path, free_port())
    log = tmp_path / "agent.log"
    proc = spawn(["-m", "agent", "run", "--config", str(rig)], log)
    try:
        wait_for(lambda: "agent started" in log.read_text(), 60, "the agent to start")
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(30)
    finally:
        _stop(proc)
    assert rc == 0, log.read_text()[-2000:]
    assert "agent stopped" in log.read_text()


def test_sigterm_during_a_plan_run_ends_the_process(tmp_path):
    rig = sim_rig_toml(tmp_path, free_port(), views=100, settle_s=0.3)
    log = tmp_path / "agent.log"
    proc = spawn(["-m", "agent", "run", "--config", str(rig), "sweep", "--param", "views=90"], log)
    try:
        wait_for(lambda: '"new": "running"' in log.read_text(), 60, "the run to start")
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(30)
        out = proc.stdout.read()
    finally:
        _stop(proc)
    assert rc == 1, log.read_text()[-2000:]  # interrupted, journaled for the next start
    assert '"interrupted": true' in out


def test_a_device_that_cannot_open_is_one_line_and_exit_3(tmp_path):
    rig = tmp_path / "rig.toml"
    rig.write_text(
        f'[rig]\nid = "devfail"\n[zenoh]\nlisten = ["tcp/127.0.0.1:{free_port()}"]\n'
        f'[storage]\nspool_dir = "{tmp_path}/s"\njournal_dir = "{tmp_path}/j"\n'
        '[devices.tt]\ndriver = "mcu.turntable"\nport = "/dev/ttyNOPE0"\n'
    )
    rc, text = _run_to_exit(tmp_path, rig)
    assert rc == 3 and "Traceback" not in text, text[-2000:]
    assert [line for line in text.splitlines() if line.startswith("error: [tt] ")], text[-2000:]
