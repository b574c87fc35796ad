"""The walking skeleton end to end: agent and host recorder as two real processes on loopback Zenoh."""

from __future__ import annotations

import json
import signal
import time

import numpy as np
import pytest

from host.runs import load_run
from tests.skeleton.helpers import free_port, sim_rig_toml, spawn, wait_for


@pytest.mark.slow
def test_sweep_recorded_by_a_separate_host_process(tmp_path):
    port = free_port()
    rig = sim_rig_toml(tmp_path, port, views=6)
    out = tmp_path / "runs"
    recorder = spawn(
        ["-m", "host", "record", "--config", str(rig), "--out", str(out), "--runs", "1", "--timeout", "90"],
        tmp_path / "recorder.log",
    )
    try:
        agent = spawn(
            ["-m", "agent", "run", "--config", str(rig), "sweep", "--wait-for-host", "30"],
            tmp_path / "agent.log",
        )
        agent_out, _ = agent.communicate(timeout=120)
        assert agent.returncode == 0, (tmp_path / "agent.log").read_text()[-3000:]
        result = json.loads(agent_out.strip().splitlines()[-1])
        assert result["run"]["state"] == "completed"
        assert result["spool"]["frames"] == 0  # every frame acknowledged, so deleted from the board
        rec_out, _ = recorder.communicate(timeout=60)
        assert recorder.returncode == 0, (tmp_path / "recorder.log").read_text()[-3000:]
    finally:
        for p in (recorder,):
            if p.poll() is None:
                p.kill()
    run_dir = json.loads(rec_out.strip().splitlines()[-1])["complete"]
    run = load_run(run_dir)
    m = run.manifest
    assert m["status"] == "complete" and m["expected_frames"] == m["received_frames"] == 6
    assert m["plan"]["kind"] == "turntable_sweep" and len(m["steps"]) == 6
    assert m["config_digest"] and m["agent_state"] == "completed"
    assert [f["step"] for f in run.frames_of("color")] == list(range(6))
    angles = [f["pose"]["turntable_deg"] for f in run.frames_of("color")]
    assert angles == pytest.approx([0, 60, 120, 180, 240, 300])
    images = [run.image(f) for f in run.frames_of("color")]
    assert images[0].shape == (180, 320, 3) and images[0].dtype == np.uint8
    # the view changes with the turntable angle, as a real object would
    assert np.abs(images[0].astype(int) - images[1].astype(int)).mean() > 1.0
    for f in run.frames:
        for key in (
            "rig",
            "run_id",
            "step",
            "camera",
            "stream",
            "sequence",
            "trigger_id",
            "capture_ns",
            "publish_ns",
            "exposure_us",
            "gain",
            "white_balance_k",
            "pose",
            "width",
            "height",
            "dtype",
            "encoding",
            "ground_truth",
            "intrinsics",
        ):
            assert key in f, key
        assert f["publish_ns"] >= f["capture_ns"]
        assert f["ground_truth"]["scene"] == "tuber"


@pytest.mark.slow
def test_daemon_answers_commands_and_shuts_down_cleanly_on_sigterm(tmp_path):
    import zenoh

    from agent.bus import Keys, call, zenoh_config
    from agent.errors import BusError

    port = free_port()
    rig = sim_rig_toml(tmp_path, port, views=3)
    agent = spawn(["-m", "agent", "run", "--config", str(rig)], tmp_path / "agent.log")
    session = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"], False))
    keys = Keys("phenorig", "simtest")
    try:
        status = wait_for(lambda: _try(call, session, keys, "status"), 30, "the agent to answer status")
        assert status["rig"] == "simtest" and status["state"] == "idle"
        alive = list(session.liveliness().get(keys.alive, timeout=5))
        assert [str(r.ok.key_expr) for r in alive if r.ok] == [keys.alive]
        with pytest.raises(BusError, match="no plan named 'nope'"):
            call(session, keys, "start", {"plan": "nope"})
        with pytest.raises(BusError, match="unknown argument"):
            call(session, keys, "start", {"plan": "sweep", "bogus": 1})
        with pytest.raises(BusError, match="RunStateError"):
            call(session, keys, "abort")
        run = call(session, keys, "start", {"plan": "sweep", "params": {"views": 2}})
        assert run["steps"] == 2
        wait_for(lambda: call(session, keys, "status")["state"] == "idle", 30, "the run to end")
        assert call(session, keys, "status")["run"]["state"] == "completed"
        agent.send_signal(signal.SIGTERM)
        assert agent.wait(20) == 0
        log = (tmp_path / "agent.log").read_text()
        assert '"agent stopped"' in log
        lines = [json.loads(line) for line in log.splitlines() if line.startswith("{")]
        assert all(line.get("rig") == "simtest" for line in lines if line["event"] == "run state")
        assert any(line.get("run_id") for line in lines if line["event"] == "run state")
    finally:
        session.close()
        if agent.poll() is None:
            agent.kill()


def _try(fn, *args):
    try:
        return fn(*args, timeout=1.0)
    except Exception:
        time.sleep(0.1)
        return None
