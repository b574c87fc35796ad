"""Issue 12, point 5: two agents on one spool/journal. The second is refused with one line naming the
holder's pid and the folder, before it touches any device; once the first is killed, its lock is
stale and the next agent takes over (and resumes nothing twice)."""

from __future__ import annotations

import signal
import subprocess
import sys

from tests.engine.e2e import Watcher, free_port, rig_toml, stop
from tests.support import REPO, spawn, wait_for


def test_a_second_agent_on_the_same_folders_is_refused_naming_the_holder(tmp_path):
    port = free_port()
    rig = rig_toml(tmp_path, port)
    other = tmp_path / "rig2.toml"  # its own port, the same (relative) spool and journal folders
    other.write_text(rig.read_text().replace(f"127.0.0.1:{port}", f"127.0.0.1:{free_port()}"))
    first = spawn(["-m", "agent", "run", "--config", str(rig)], tmp_path / "first.log")
    watch = Watcher(port)
    second = None
    try:
        wait_for(lambda: watch.try_call("status"), 30, "the first agent to answer")
        second = subprocess.run(
            [sys.executable, "-m", "agent", "run", "--config", str(other)],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert second.returncode == 1
        [line] = [x for x in second.stderr.splitlines() if x.startswith("error:")]
        assert f"pid {first.pid}" in line and str(tmp_path / "spool") in line and "in use" in line
        assert "Traceback" not in second.stderr and "device open" not in second.stderr
        assert watch.call("status")["state"] == "idle"  # the first agent is untouched

        first.send_signal(signal.SIGKILL)  # its lock file stays behind, stale
        first.wait(10)
        third = spawn(["-m", "agent", "run", "--config", str(other)], tmp_path / "third.log")
        try:
            wait_for(lambda: "agent started" in (tmp_path / "third.log").read_text(), 30, "the takeover")
            assert "stale lock taken over" in (tmp_path / "third.log").read_text()
            assert (tmp_path / "spool" / "enginetest" / ".lock").read_text().split()[0] == str(third.pid)
        finally:
            assert stop(third) == 0
    finally:
        watch.close()
        if first.poll() is None:
            first.kill()
