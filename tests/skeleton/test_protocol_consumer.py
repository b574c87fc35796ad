"""A third-party consumer written only from docs/protocol.md (tests/skeleton/doc_consumer.py), run as a
separate process that can import nothing but the standard library, eclipse-zenoh and numpy; the agent
under test is a separate process too."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.skeleton.helpers import REPO, free_port, sim_rig_toml, spawn


@pytest.mark.slow
def test_plain_zenoh_consumer_receives_verifies_and_acknowledges_frames(tmp_path):
    port = free_port()
    rig = sim_rig_toml(tmp_path, port, views=3, rig="doc", status_period_s=0.2)
    agent = spawn(["-m", "agent", "run", "--config", str(rig)], tmp_path / "agent.log")
    try:
        done = subprocess.run(
            [
                sys.executable,
                str(REPO / "tests/skeleton/doc_consumer.py"),
                str(port),
                "doc",
                str(REPO / "docs/protocol.md"),
            ],
            cwd=tmp_path,  # not the repository: PhenoRig is not on its path either
            capture_output=True,
            text=True,
            timeout=120,
        )
    finally:
        agent.terminate()
        agent.wait(20)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert sorted(summary["frames"].values()) == [0, 1, 2]
    assert summary["manifest_expected_frames"] == 3 and summary["states"][-1] == "completed"
    assert summary["spool_frames"] == 0
    assert summary["ok_reply_to_refused"] is None  # an error is reply.err, never reply.ok
    err = summary["error_reply"]
    assert err["ok"] is False and err["error"] == "CommandError" and "no_such_table" in err["message"]
