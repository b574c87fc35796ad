"""Nothing lost, end to end: agent and host recorder as real processes on loopback Zenoh, killed and
cut off mid-run."""

from __future__ import annotations

import signal

import pytest
import zenoh

from agent.bus import zenoh_config
from tests.engine.e2e import (
    RIG,
    Watcher,
    agent,
    assert_complete_once,
    completed_run_dir,
    free_port,
    gantry_rig_toml,
    recorder,
    rig_toml,
    stop,
    stored_lines,
    wait_for,
)

pytestmark = pytest.mark.slow  # real agent and recorder processes


def test_host_recorder_killed_for_several_steps_then_restarted_gets_every_frame_once(tmp_path):
    port = free_port()
    rig = rig_toml(tmp_path, port, views=10, settle_s=0.3)
    out = tmp_path / "runs"
    rec = recorder(rig, out)
    ag = agent(rig)
    watch = Watcher(port)
    rec2 = None
    try:
        wait_for(lambda: watch.try_call("status"), 30, "the agent to answer")
        run = watch.call("start", {"plan": "sweep"})
        wait_for(lambda: len(stored_lines(out)) >= 2, 60, "the first frames stored")
        rec.send_signal(signal.SIGKILL)
        rec.wait(10)
        # the step events reach this watcher a little after the agent: a step it has not heard of yet
        # may still have been acknowledged before the kill, so wait one step more than is asserted
        killed_at = watch.steps_done()
        wait_for(
            lambda: watch.steps_done() >= min(10, killed_at + 4), 60, "four steps while the host is down"
        )
        if killed_at <= 6:
            assert watch.call("status")["spool"]["frames"] >= 3  # held on the board meanwhile
        rec2 = recorder(rig, out)
        rec_out, _ = rec2.communicate(timeout=90)
        assert rec2.returncode == 0, (tmp_path / "recorder.log").read_text()[-3000:]
        wait_for(lambda: watch.call("status")["run"]["state"] == "completed", 30, "completion")
        wait_for(lambda: watch.call("status")["spool"]["frames"] == 0, 30, "every frame acknowledged")
        assert stop(ag) == 0
    finally:
        watch.close()
        for p in (rec, rec2, ag):
            if p is not None and p.poll() is None:
                p.kill()
    run_dir = completed_run_dir(rec_out)
    assert run_dir.name == run["run_id"]
    assert_complete_once(run_dir, 10)


def test_agent_killed_mid_run_resumes_after_restart_without_gaps_or_duplicates(tmp_path):
    port = free_port()
    rig = rig_toml(tmp_path, port, views=10, settle_s=0.2)
    out = tmp_path / "runs"
    rec = recorder(rig, out)
    ag = agent(rig)
    ag2 = None
    watch = Watcher(port)
    try:
        wait_for(lambda: watch.try_call("status"), 30, "the agent to answer")
        watch.call("start", {"plan": "sweep"})
        wait_for(lambda: watch.steps_done() >= 4, 60, "four steps done")
        ag.send_signal(signal.SIGKILL)  # a power cut, as far as the agent can tell
        ag.wait(10)
        done_before = watch.steps_done()
        run_id = watch.of("step")[0]["run_id"]
        ag2 = agent(rig)  # the daemon: resumes the journaled run on start-up
        rec_out, _ = rec.communicate(timeout=120)
        assert rec.returncode == 0, (tmp_path / "recorder.log").read_text()[-3000:]
        wait_for(
            lambda: (watch.try_call("status") or {}).get("run", {}).get("state") == "completed",
            30,
            "the resumed run to complete",
        )
        status = watch.call("status")
        assert status["run"]["run_id"] == run_id
        # resumed after the last journaled step: at most the step under way when killed is done again
        assert done_before <= status["run"]["restored_from_step"] <= done_before + 1
        wait_for(lambda: watch.call("status")["spool"]["frames"] == 0, 30, "every frame acknowledged")
        assert stop(ag2) == 0
    finally:
        watch.close()
        for p in (rec, ag, ag2):
            if p is not None and p.poll() is None:
                p.kill()
    run_dir = completed_run_dir(rec_out)
    assert run_dir.name == run_id
    # (the recorder may finish on the last frame before the agent's "completed" event reaches it)
    assert_complete_once(run_dir, 10)
    log = (tmp_path / "agent.log").read_text()
    assert '"journaled run restored"' in log


def test_zenoh_link_cut_then_restored_delivers_the_frames(tmp_path):
    from host.recorder import Recorder

    port = free_port()
    rig = rig_toml(tmp_path, port, views=12, settle_s=0.3)
    out = tmp_path / "runs"
    ag = agent(rig)
    watch = Watcher(port)
    conf = lambda: zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"], False)  # noqa: E731
    session = zenoh.open(conf())
    rec = Recorder(out, session, rig=RIG)
    try:
        wait_for(lambda: watch.try_call("status"), 30, "the agent to answer")
        run = watch.call("start", {"plan": "sweep"})
        wait_for(lambda: rec.frames_stored >= 2, 60, "frames before the cut")
        rec.close()
        session.close()  # the link is gone: the agent keeps capturing into its spool
        cut_at = watch.steps_done()
        wait_for(lambda: watch.steps_done() >= min(12, cut_at + 3), 60, "steps during the cut")
        if cut_at < 12:
            assert watch.call("status")["spool"]["frames"] > 0  # captured meanwhile, held on the board
        session = zenoh.open(conf())
        rec = Recorder(out, session, rig=RIG)
        [run_dir] = rec.wait_complete(1, timeout=60)
        assert run_dir.name == run["run_id"]
        wait_for(lambda: watch.call("status")["spool"]["frames"] == 0, 30, "acks to empty the spool")
        assert stop(ag) == 0
    finally:
        rec.close()
        session.close()
        watch.close()
        if ag.poll() is None:
            ag.kill()
    assert_complete_once(run_dir, 12)


def test_a_full_spool_suspends_the_run_until_acknowledgements_free_room(tmp_path):
    port = free_port()
    rig = rig_toml(tmp_path, port, views=8, spool_mb=0.35)  # room for three frames of ~100 kB
    out = tmp_path / "runs"
    ag = agent(rig)
    watch = Watcher(port)
    rec = None
    try:
        wait_for(lambda: watch.try_call("status"), 30, "the agent to answer")
        run = watch.call("start", {"plan": "sweep"})
        status = wait_for(
            lambda: (s := watch.call("status"))["run"]["state"] == "paused" and s, 60, "suspension"
        )
        assert "spool full" in status["suspended_by"] and status["spool"]["full"]
        assert status["run"]["step"] < 8
        watch.call("pause")  # the operator pauses too: the run must hold after the spool drains
        rec = recorder(rig, out)
        wait_for(
            lambda: (s := watch.call("status"))["suspended_by"] is None and s["run"]["state"] == "paused",
            60,
            "the suspension to clear while the user's pause holds",
        )
        with pytest.raises(Exception, match="cannot pause a run that is paused"):
            watch.call("pause")
        watch.call("resume")
        rec_out, _ = rec.communicate(timeout=90)
        assert rec.returncode == 0, (tmp_path / "recorder.log").read_text()[-3000:]
        wait_for(lambda: watch.call("status")["run"]["state"] == "completed", 30, "completion")
        assert stop(ag) == 0
    finally:
        watch.close()
        for p in (ag, rec):
            if p is not None and p.poll() is None:
                p.kill()
    assert_complete_once(completed_run_dir(rec_out), 8)
    states = [(e["from"], e["to"]) for e in watch.of("state", run["run_id"])]
    assert ("running", "paused") in states and ("paused", "running") in states
    assert states[-1] == ("running", "completed")


def test_motion_fault_mid_sweep_faults_the_run_with_the_cause_and_leaves_the_rig_safe(tmp_path):
    port = free_port()
    rig = rig_toml(tmp_path, port, views=8, turntable_extra="fail_after_moves = 3")
    ag = agent(rig)
    watch = Watcher(port)
    try:
        wait_for(lambda: watch.try_call("status"), 30, "the agent to answer")
        run = watch.call("start", {"plan": "sweep"})
        wait_for(lambda: watch.call("status")["run"]["state"] == "faulted", 60, "the fault")
        fault = watch.fault_event(run["run_id"])
        assert fault["device"] == "turntable" and "jammed" in fault["error"]
        status = watch.call("status")
        assert status["run"]["step"] == 3 and status["run"]["error_device"] == "turntable"
        assert status["devices"]["strobe"]["lit"] is False
        assert status["state"] == "idle"  # a new run may start
        with pytest.raises(Exception, match="cannot pause a run that is faulted"):
            watch.call("pause")
        assert stop(ag) == 0
    finally:
        watch.close()
        if ag.poll() is None:
            ag.kill()


def test_grbl_alarm_on_the_raster_faults_the_run_as_a_process(tmp_path):
    """The agent process drives the GRBL emulator; a hard-limit alarm on the way to the first target
    (after homing) faults the run with the cause; the gantry is left stopped and in alarm."""
    port = free_port()
    rig = gantry_rig_toml(tmp_path, port, "grblsim://e2e-alarm?time_scale=0.01&alarm_mid_move=1")
    ag = agent(rig)
    watch = Watcher(port)
    try:
        wait_for(lambda: watch.try_call("status"), 30, "the agent to answer")
        run = watch.call("start", {"plan": "raster"})
        wait_for(lambda: watch.call("status")["run"]["state"] == "faulted", 30, "the fault")
        fault = watch.fault_event(run["run_id"])
        assert fault["device"] == "gantry" and "ALARM:1" in fault["error"] and "Hard limit" in fault["error"]
        status = watch.call("status")
        assert status["run"]["step"] == 0 and status["run"]["frames_sent"] == 0
        assert status["devices"]["strobe"]["lit"] is False
        assert status["devices"]["gantry"]["pose"]["confirmed"] is False  # position lost: re-home first
        assert stop(ag) == 0
    finally:
        watch.close()
        if ag.poll() is None:
            ag.kill()


def test_gantry_raster_on_grbl_homes_visits_serpentine_targets_and_records_their_poses(tmp_path):
    from host.runs import load_run

    port = free_port()
    rig = gantry_rig_toml(tmp_path, port, "grblsim://e2e-raster?time_scale=0.01", counts=(3, 2))
    out = tmp_path / "runs"
    rec = recorder(rig, out)
    ag = agent(rig)
    watch = Watcher(port)
    try:
        wait_for(lambda: watch.try_call("status"), 30, "the agent to answer")
        run = watch.call("start", {"plan": "raster"})
        rec_out, _ = rec.communicate(timeout=90)
        assert rec.returncode == 0, (tmp_path / "recorder.log").read_text()[-3000:]
        wait_for(lambda: watch.call("status")["run"]["state"] == "completed", 30, "completion")
        pose = watch.call("status")["devices"]["gantry"]["pose"]
        assert stop(ag) == 0
    finally:
        watch.close()
        for p in (ag, rec):
            if p.poll() is None:
                p.kill()
    run_dir = completed_run_dir(rec_out)
    assert run_dir.name == run["run_id"]
    assert_complete_once(run_dir, 6)
    frames = load_run(run_dir).frames_of("color")
    xy = [(round(f["pose"]["x_mm"], 1), round(f["pose"]["y_mm"], 1)) for f in frames]
    assert xy == [(50, 50), (150, 50), (250, 50), (250, 150), (150, 150), (50, 150)]
    assert all(f["pose"]["confirmed"] for f in frames)
    assert (pose["x_mm"], pose["y_mm"], pose["z_mm"]) == (599.0, 399.0, 149.0)  # returned home
