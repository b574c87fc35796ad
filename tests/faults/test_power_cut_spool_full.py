"""Issue 12, point 1: a run suspended by a full spool, then a power cut (kill -9 of the agent while the
host is away). After the restart it must resume by itself once acknowledgements free the spool, not
sit paused like a user's pause, and the journal must say the agent stopped without a shutdown."""

from __future__ import annotations

import json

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
