"""Issue 12, point 1: a run suspended by a full spool, then a power cut (kill -9 of the agent while the
host is away). After the restart it must resume by itself once acknowledgements free the spool, not
sit paused like a user's pause, and the journal must say the agent stopped without a shutdown."""

from __future__ import annotations

import json
import shutil
import threading
import time

import pytest

from agent.capture.journal import Journal, _parse
from tests.engine.e2e import RIG


def _records(path):
    return [r for r in (_parse(line) for line in path.read_bytes().splitlines(keepends=True)) if r]


def test_power_cut_while_the_spool_is_full_resumes_by_itself_with_every_frame_once(scenario):
    s = scenario(("spool_full", "kill_agent"))
    outcome = s.run(timeout=120)
    assert outcome.ok, outcome
    [journal] = (s.tmp / "journal" / RIG).glob("*.journal")
    states = [r for r in _records(journal) if r["type"] == "state"]
    suspended = [r for r in states if r["to"] == "paused" and r.get("paused_by") == "suspender"]
    assert suspended and "spool full" in suspended[0]["suspended_by"]
    [crash] = [r for r in states if r.get("interrupted")]  # written by the restart: no shutdown did
    assert crash["paused_by"] == "suspender" and "without a clean shutdown" in crash["reason"]
    assert states[-1]["to"] == "completed"
    assert states.index(crash) < len(states) - 1 and states[states.index(crash) + 1]["to"] == "running"
    log = (s.tmp / "agent.log").read_text()
    assert "stale lock taken over" in log  # the killed agent's lock file was left behind
    assert json.loads(journal.read_text().splitlines()[0].split("\t")[0])["type"] == "plan"


def test_the_journal_tells_a_users_pause_from_a_suspension_and_reads_older_journals(tmp_path):
    journal = Journal(tmp_path)
    rj = journal.create({"run_id": "r1", "plan_name": "p", "plan": {}, "created_ns": 1})
    rj.state("running")
    rj.state("paused", suspended_by="spool full")  # an older agent: no paused_by
    rj.close()
    [run] = journal.unfinished()
    assert run.paused_by == "suspender" and not run.user_paused
    rj = journal.reopen("r1")
    rj.state("paused", paused_by="user", suspended_by="spool full")  # the user paused it meanwhile
    rj.close()
    [run] = journal.unfinished()
    assert run.user_paused and run.suspended_by == "spool full"
    rj = journal.reopen("r1")
    rj.state("paused", interrupted=True)  # an older agent's shutdown of a running run
    rj.close()
    [run] = journal.unfinished()
    assert run.paused_by == "shutdown" and not run.user_paused


def _engine(journal_dir, hold):
    from agent.capture.engine import ConditionSuspender, RunEngine
    from tests.engine.fakes import FakeCamera, FakeStrobe, FakeTurntable, RecordingSink

    devices = {"turntable": FakeTurntable(), "cam0": FakeCamera(), "strobe": FakeStrobe()}
    suspender = ConditionSuspender("spool", lambda: "spool full (test)" if hold.is_set() else None)
    sink = RecordingSink()
    engine = RunEngine(
        "rig",
        devices,
        sink,
        lambda e: None,
        journal=Journal(journal_dir),
        suspenders=[suspender],
        poll_s=0.01,
    )
    return engine, sink


@pytest.mark.parametrize("user_pauses", [False, True], ids=["suspended", "suspended-then-user-paused"])
def test_what_a_power_cut_leaves_in_the_journal_resumes_a_suspension_but_keeps_a_users_pause(
    tmp_path, user_pauses
):
    from agent.capture.engine import RunState
    from agent.capture.plans import TurntableSweep
    from tests.engine.fakes import wait_for

    hold = threading.Event()
    plan = TurntableSweep(turntable="turntable", views=4, settle_s=0.0, cameras=["cam0"], strobe="strobe")
    first, _ = _engine(tmp_path / "live", hold)
    hold.set()
    run = first.start("sweep", plan)
    wait_for(lambda: run.state == RunState.PAUSED and run.suspended_by, what="suspended")
    if user_pauses:
        first.pause()  # the operator pauses the suspended run: that must survive the power cut
    shutil.copytree(tmp_path / "live", tmp_path / "after_cut")  # what the card holds when power goes
    first.interrupt(timeout=5)

    second, sink = _engine(tmp_path / "after_cut", hold)
    [pending] = Journal(tmp_path / "after_cut").unfinished()
    assert pending.user_paused == user_pauses and pending.paused_by == (
        "user" if user_pauses else "suspender"
    )
    restored = second.restore(pending)
    if user_pauses:
        assert restored.state == RunState.PAUSED and restored.user_paused
        hold.clear()
        time.sleep(0.2)
        assert restored.state == RunState.PAUSED  # the condition cleared; the user's pause holds
        second.resume()
    else:
        wait_for(lambda: restored.state == RunState.PAUSED and restored.suspended_by, what="held again")
        hold.clear()  # acknowledgements free the spool: it goes on by itself
    second.wait(10)
    assert restored.state == RunState.COMPLETED and sorted(int(f.split(":")[1]) for f in sink.frames) == [
        0,
        1,
        2,
        3,
    ]
