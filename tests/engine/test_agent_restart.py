"""The Agent in-process: a shutdown mid-run keeps it resumable; a torn spool frame of a completed step
is reported on start-up and re-captured; a recorder then gets every frame once."""

from __future__ import annotations

import zenoh

from agent.bus import zenoh_config
from agent.config import load_config
from agent.daemon import Agent
from host.recorder import Recorder
from tests.engine.e2e import RIG, assert_complete_once, free_port, rig_toml
from tests.engine.fakes import wait_for


def test_shutdown_mid_run_then_torn_frame_is_recaptured_after_restart(tmp_path):
    port = free_port()
    config = load_config(rig_toml(tmp_path, port, views=6, settle_s=0.1))
    first = Agent(config)
    first.start()
    try:
        run = first.engine.start("sweep", config.plans["sweep"])
        wait_for(lambda: run.next_step >= 3, 30, "three steps")
    finally:
        first.shutdown()  # SIGTERM path: interrupted, not aborted
    assert run.state.value == "paused" and run.interrupted
    done = run.next_step
    assert 3 <= done < 6
    spool_dir = config.storage.spool_dir / RIG / run.run_id
    torn = spool_dir / "00000001.cam0.color.frame"
    torn.write_bytes(torn.read_bytes()[:-1000])  # the card lost the tail of step 1's frame

    second = Agent(config)
    second.start()
    session = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"], False))
    recorder = Recorder(tmp_path / "runs", session, rig=RIG)
    try:
        [event] = [e for e in second.events if e["type"] == "torn"]
        assert event["run_id"] == run.run_id and event["step"] == 1 and "checksum" in event["why"]
        resumed = second.engine.run
        assert resumed.run_id == run.run_id and resumed.restored_from_step == 1
        [run_dir] = recorder.wait_complete(1, timeout=60)
        wait_for(lambda: resumed.state.value == "completed", 30, "the resumed run to complete")
        wait_for(lambda: len(second.spool) == 0, 30, "every frame acknowledged")
        wait_for(
            lambda: recorder.runs[(RIG, run.run_id)].manifest.get("agent_state") == "completed",
            10,
            "the recorder to hear the run completed",
        )
    finally:
        recorder.close()
        session.close()
        second.shutdown()
    m = assert_complete_once(run_dir, 6)
    assert m["agent_state"] == "completed"
    assert not second.journal.unfinished()
