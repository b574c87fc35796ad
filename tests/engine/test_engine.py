"""Run engine in-process: states and transitions, deferred pause, immediate abort, safe state, retries,
suspension on a full spool, progress, and resuming a journaled run without gaps or duplicates."""

from __future__ import annotations

import pytest

from agent.capture.engine import ConditionSuspender, RunEngine, RunState, SpoolSuspender
from agent.capture.journal import Journal
from agent.capture.plans import Burst, Stream, TurntableSweep
from agent.capture.spool import Spool
from agent.errors import RunStateError
from tests.engine.fakes import FakeCamera, FakeStrobe, FakeTurntable, RecordingSink, wait_for


def sweep(views: int = 4, settle_s: float = 0.0, **kw) -> TurntableSweep:
    return TurntableSweep(
        turntable="turntable", views=views, settle_s=settle_s, cameras=["cam0"], strobe="strobe", **kw
    )


def make_engine(tmp_path, *, turntable=None, camera=None, sink=None, suspenders=None, retries=2):
    devices = {
        "turntable": turntable or FakeTurntable(),
        "cam0": camera or FakeCamera(),
        "strobe": FakeStrobe(),
    }
    events: list[dict] = []
    sink = sink or RecordingSink()
    engine = RunEngine(
        "rig",
        devices,
        sink,
        events.append,
        grab_timeout_s=1.0,
        camera_retries=retries,
        journal=Journal(tmp_path / "journal"),
        suspenders=suspenders,
        poll_s=0.01,
    )
    return engine, devices, events, sink


def states(events):
    return [(e["from"], e["to"]) for e in events if e["type"] == "state"]


def test_a_sweep_completes_with_every_transition_published_and_journaled(tmp_path):
    engine, devices, events, sink = make_engine(tmp_path)
    run = engine.start("sweep", sweep(views=4))
    engine.wait(10)
    assert run.state == RunState.COMPLETED
    assert states(events) == [("idle", "running"), ("running", "completed")]
    assert sink.frames == [f"{run.run_id}:{i}:cam0:color" for i in range(4)]
    assert devices["turntable"].moves == [0, 90, 180, 270] and devices["turntable"].homes == 1
    assert [e["step"] for e in events if e["type"] == "step"] == [0, 1, 2, 3]
    assert events[0]["manifest"]["expected_frames"] == 4
    journaled = Journal(tmp_path / "journal").load(Journal(tmp_path / "journal").path_of(run.run_id))
    assert journaled.state == "completed" and journaled.completed_steps == {0, 1, 2, 3}
    assert run.progress()["percent"] == 100.0 and run.progress()["remaining_s"] == 0.0


def test_pause_is_deferred_to_the_next_checkpoint_and_resume_carries_on(tmp_path):
    sink = RecordingSink()
    engine, _, events, _ = make_engine(tmp_path, sink=sink)
    sink.gate.clear()  # hold the engine inside step 0's delivery
    run = engine.start("sweep", sweep(views=3))
    wait_for(lambda: len(devices_grabs(engine)) == 1, what="step 0 grabbed")
    engine.pause()
    assert run.state == RunState.PAUSING  # not yet: step 0 is still being delivered
    sink.gate.set()
    wait_for(lambda: run.state == RunState.PAUSED, what="paused at the checkpoint")
    # paused at a checkpoint: every step begun is captured, spooled and journaled; none is half done
    # (step 1 may have begun moving, overlapping step 0's delivery, before the pause came)
    assert run.next_step in (1, 2) and run.next_step == len(sink.frames) == len(devices_grabs(engine))
    with pytest.raises(RunStateError, match="cannot pause a run that is paused"):
        engine.pause()
    engine.resume()
    engine.wait(10)
    assert run.state == RunState.COMPLETED and len(sink.frames) == 3
    assert states(events) == [
        ("idle", "running"),
        ("running", "pausing"),
        ("pausing", "paused"),
        ("paused", "running"),
        ("running", "completed"),
    ]


def devices_grabs(engine):
    return engine.devices["cam0"].triggers


def test_abort_is_immediate_even_during_a_long_settle_and_leaves_the_rig_safe(tmp_path):
    engine, devices, events, _ = make_engine(tmp_path)
    run = engine.start("sweep", sweep(views=3, settle_s=30.0))
    wait_for(lambda: devices["turntable"].moves, what="the first move")
    devices["strobe"].lit = True
    engine.abort("operator said so")
    engine.wait(5)
    assert run.state == RunState.ABORTED and run.error == "operator said so"
    assert states(events)[-2:] == [("running", "aborting"), ("aborting", "aborted")]
    assert devices["turntable"].stops >= 1 and devices["strobe"].lit is False
    assert devices["cam0"].grabs == 0


def test_abort_stops_a_move_under_way(tmp_path):
    engine, devices, _, _ = make_engine(tmp_path, turntable=FakeTurntable(move_s=30.0))
    run = engine.start("sweep", sweep(views=3, home_on_abort=True))
    wait_for(lambda: run.state == RunState.RUNNING and run.started_ns, what="started")
    engine.abort()
    engine.wait(5)
    assert run.state == RunState.ABORTED
    assert devices["turntable"].homes == 1  # home_on_abort


@pytest.mark.parametrize(
    "state", ["idle", "running", "pausing", "paused", "aborting", "aborted", "completed", "faulted"]
)
def test_pause_resume_abort_in_every_state(tmp_path, state):
    sink = RecordingSink()
    turntable = FakeTurntable(fault_at_move=0 if state == "faulted" else None)
    engine, _, _, _ = make_engine(tmp_path, sink=sink, turntable=turntable)
    if state == "idle":
        for cmd in (engine.pause, engine.resume, engine.abort):
            with pytest.raises(RunStateError, match="no run has been started"):
                cmd()
        return
    sink.gate.clear()
    run = engine.start("sweep", sweep(views=3))
    if state == "pausing":
        wait_for(lambda: devices_grabs(engine), what="step 0 grabbed")
        engine.pause()
    elif state == "paused":
        engine.pause()
        sink.gate.set()
        wait_for(lambda: run.state == RunState.PAUSED, what="paused")
    elif state == "aborting":
        # the abort must wait for the delivery gate: hold it there
        wait_for(lambda: devices_grabs(engine) or run.state == RunState.FAULTED, what="step 0 grabbed")
        engine.abort()
    elif state in ("aborted", "completed", "faulted"):
        sink.gate.set()
        if state == "aborted":
            engine.abort()
        engine.wait(10)
    assert run.state.value == state
    allowed = {
        "running": {"pause", "abort"},
        "pausing": {"resume", "abort"},
        "paused": {"resume", "abort"},
        "aborting": set(),
        "aborted": set(),
        "completed": set(),
        "faulted": set(),
    }[state]
    for name in ("pause", "resume", "abort"):
        if name in allowed:
            continue
        with pytest.raises(RunStateError, match=f"cannot {name} a run that is {state}"):
            getattr(engine, name)()
        assert run.state.value == state  # a refused command changes nothing
    legal = {"running": ["pause", "resume", "abort"], "pausing": ["resume", "abort"], "paused": ["abort"]}
    for name in legal.get(state, []):
        getattr(engine, name)()
    sink.gate.set()
    engine.wait(10)
    assert run.state == (
        RunState[state.upper()] if state in ("aborted", "completed", "faulted") else RunState.ABORTED
    )


def test_illegal_start_while_busy_is_refused(tmp_path):
    sink = RecordingSink()
    engine, _, _, _ = make_engine(tmp_path, sink=sink)
    sink.gate.clear()
    run = engine.start("sweep", sweep(views=2))
    with pytest.raises(RunStateError, match=f"run {run.run_id} is running; abort it first"):
        engine.start("other", sweep(views=5))
    sink.gate.set()
    engine.wait(10)


def test_motion_fault_fails_fast_names_the_device_and_makes_everything_safe(tmp_path):
    engine, devices, events, sink = make_engine(tmp_path, turntable=FakeTurntable(fault_at_move=2))
    run = engine.start("sweep", sweep(views=5))
    engine.wait(10)
    assert run.state == RunState.FAULTED
    fault = [e for e in events if e.get("to") == "faulted"][0]
    assert fault["device"] == "turntable" and "ALARM:1 hard limit" in fault["error"]
    assert fault["progress"]["error_device"] == "turntable"
    assert len(devices["turntable"].moves) == 2 and len(sink.frames) == 2  # no retry of the move
    assert devices["turntable"].stops >= 1 and devices["strobe"].offs >= 1 and not devices["strobe"].lit


def test_transient_camera_faults_are_retried_a_bounded_number_of_times(tmp_path):
    camera = FakeCamera(fail_grabs={2, 3})  # step 1 fails twice, then succeeds
    engine, _, _, sink = make_engine(tmp_path, camera=camera, retries=2)
    run = engine.start("sweep", sweep(views=3))
    engine.wait(10)
    assert run.state == RunState.COMPLETED and len(sink.frames) == 3 and camera.grabs == 5

    camera = FakeCamera(fail_grabs={2, 3, 4})  # three failures in a row: over the bound
    engine, _, events, sink = make_engine(tmp_path / "b", camera=camera, retries=2)
    run = engine.start("sweep", sweep(views=3))
    engine.wait(10)
    assert run.state == RunState.FAULTED and run.error_device == "cam0" and camera.grabs == 4


def test_a_full_spool_suspends_the_run_and_acknowledgements_resume_it(tmp_path):
    spool = Spool(tmp_path / "spool", max_bytes=3000)  # three 1000-byte frames
    sink = RecordingSink(spool)
    engine, _, events, _ = make_engine(tmp_path, sink=sink, suspenders=[SpoolSuspender(spool)])
    run = engine.start("sweep", sweep(views=6))
    wait_for(lambda: run.state == RunState.PAUSED, what="suspension")
    assert run.suspended_by.startswith("spool full") and len(sink.frames) == 3
    assert engine.status()["suspended_by"] == run.suspended_by
    spool.ack(sink.frames[:2])  # the host stored two: room for two more
    wait_for(lambda: len(sink.frames) == 5, what="two more frames")
    spool.ack(sink.frames[2:])
    engine.wait(10)
    assert run.state == RunState.COMPLETED
    assert sink.frames == [f"{run.run_id}:{i}:cam0:color" for i in range(6)]  # none dropped or doubled
    paused = [e for e in events if e.get("to") == "paused"]
    assert paused and all("spool full" in e["suspended_by"] for e in paused)


def test_a_user_pause_during_a_suspension_holds_after_it_clears(tmp_path):
    blocked = {"on": True}
    sus = ConditionSuspender("test", lambda: "host away" if blocked["on"] else None)
    engine, _, _, sink = make_engine(tmp_path, suspenders=[sus])
    run = engine.start("sweep", sweep(views=2))
    wait_for(lambda: run.state == RunState.PAUSED, what="suspended")
    engine.pause()
    blocked["on"] = False
    wait_for(lambda: run.suspended_by is None, what="suspension cleared")
    assert run.state == RunState.PAUSED and not sink.frames
    engine.resume()
    engine.wait(10)
    assert run.state == RunState.COMPLETED


def test_interrupted_run_resumes_from_the_last_completed_step_without_gaps_or_duplicates(tmp_path):
    import threading

    spool = Spool(tmp_path / "spool", max_bytes=10**7)
    sink = RecordingSink(spool, block_after=3)
    engine, _, _, _ = make_engine(tmp_path, sink=sink)
    sink.gate.clear()
    run = engine.start("sweep", sweep(views=6))
    wait_for(lambda: sink.calls == 4, what="three steps delivered, the fourth held")
    threading.Timer(0.2, sink.gate.set).start()  # the held delivery finishes while interrupting
    engine.interrupt(timeout=5)
    assert run.state == RunState.PAUSED
    done_before = run.next_step

    journal = Journal(tmp_path / "journal")
    [pending] = journal.unfinished()
    assert pending.interrupted and pending.next_step == done_before
    engine2, _, events2, _ = make_engine(tmp_path, sink=sink)
    run2 = engine2.restore(pending)
    engine2.wait(10)
    assert run2.run_id == run.run_id and run2.state == RunState.COMPLETED
    assert events2[0]["resumed_from_step"] == done_before
    ids = sink.frames
    assert sorted(ids) == sorted(set(ids)) and len(ids) == 6
    assert sorted(int(f.split(":")[1]) for f in ids) == list(range(6))
    assert not journal.unfinished()


def test_a_user_paused_run_is_restored_paused_and_resumed_by_command(tmp_path):
    engine, _, _, sink = make_engine(tmp_path)
    sink.gate.clear()
    run = engine.start("sweep", sweep(views=3))
    engine.pause()
    sink.gate.set()
    wait_for(lambda: run.state == RunState.PAUSED, what="paused")
    engine.interrupt(timeout=5)
    [pending] = Journal(tmp_path / "journal").unfinished()
    assert pending.interrupted and pending.user_paused  # stopped, and the user's pause is kept
    engine2, _, _, sink2 = make_engine(tmp_path)
    run2 = engine2.restore(pending)
    assert run2.state == RunState.PAUSED
    engine2.resume()
    engine2.wait(10)
    assert run2.state == RunState.COMPLETED and len(sink2.frames) == 3 - run.next_step


def test_a_pause_requested_before_a_shutdown_is_kept_after_the_restart(tmp_path):
    sink = RecordingSink()
    engine, _, _, _ = make_engine(tmp_path, sink=sink)
    sink.gate.clear()
    run = engine.start("sweep", sweep(views=3))
    wait_for(lambda: devices_grabs(engine), what="step 0 grabbed")
    engine.pause()  # pausing: the checkpoint is not reached before the shutdown
    engine.interrupt(timeout=0.2)
    sink.gate.set()
    engine.wait(5)
    assert run.state == RunState.PAUSED
    [pending] = Journal(tmp_path / "journal").unfinished()
    assert pending.interrupted and pending.user_paused
    engine2, _, _, _ = make_engine(tmp_path)
    assert engine2.restore(pending).state == RunState.PAUSED
    engine2.abort()
    engine2.wait(5)


def test_starting_the_same_plan_again_continues_the_restored_run(tmp_path):
    engine, _, _, sink = make_engine(tmp_path)
    sink.gate.clear()
    plan = sweep(views=3)
    run = engine.start("sweep", plan)
    engine.interrupt(timeout=0.2)
    sink.gate.set()
    engine.wait(5)
    [pending] = Journal(tmp_path / "journal").unfinished()
    engine2, _, _, sink2 = make_engine(tmp_path)
    engine2.restore(pending, auto_resume=False)
    again = engine2.start("sweep", plan)
    assert again.run_id == run.run_id
    engine2.wait(10)
    assert again.state == RunState.COMPLETED


def test_progress_reports_step_of_n_elapsed_and_remaining(tmp_path):
    engine, _, events, _ = make_engine(tmp_path, camera=FakeCamera(grab_s=0.01))
    run = engine.start("sweep", sweep(views=5))
    engine.wait(10)
    steps = [e["progress"] for e in events if e["type"] == "step"]
    assert [p["step"] for p in steps] == [1, 2, 3, 4, 5] and all(p["steps"] == 5 for p in steps)
    import statistics

    totals = [t.total_s for t in run.timings]
    assert all(t >= 0.01 for t in totals)  # each step includes its 10 ms grab
    for k, p in enumerate(steps, 1):  # remaining = median step time so far x steps left
        assert p["remaining_s"] == pytest.approx(statistics.median(totals[:k]) * (5 - k), abs=2e-3)
    assert steps[-1]["elapsed_s"] >= 0.05
    timing = engine.timing_summary()
    assert timing["grab_s"] >= 0.01 and timing["overhead_s"] < timing["total_s"]


def test_stream_and_burst_are_paced_and_strobed(tmp_path):
    import time as _t

    engine, devices, _, sink = make_engine(tmp_path)
    t0 = _t.monotonic()
    run = engine.start("burst", Burst(cameras=["cam0"], strobe="strobe", frames=5, rate_hz=50.0))
    engine.wait(10)
    assert run.state == RunState.COMPLETED and len(sink.frames) == 5
    assert _t.monotonic() - t0 >= 4 / 50.0  # five triggers at 50 Hz span 80 ms
    assert [p[0] for p in devices["strobe"].pulses] == [f"{run.run_id}:{i}" for i in range(5)]
    run = engine.start("stream", Stream(cameras=["cam0"], frames=3, rate_hz=100.0))
    engine.wait(10)
    assert run.state == RunState.COMPLETED and len(sink.frames) == 8


def test_a_stream_the_spool_cannot_keep_up_with_is_suspended_with_the_reason_and_loses_nothing(tmp_path):
    """A card slower than the stream: the run says so (a suspension naming the cause), never drops."""
    import time as _t

    class SlowCard(RecordingSink):
        def __call__(self, run, step, frameset, pose):
            _t.sleep(0.06)  # writing a frame set takes 60 ms; the stream asks for one every 20 ms
            return super().__call__(run, step, frameset, pose)

    engine, _, events, sink = make_engine(tmp_path, sink=SlowCard())
    engine.pace.max_lag_s, engine.pace.hold_s = 0.2, 0.2
    run = engine.start("stream", Stream(cameras=["cam0"], frames=15, rate_hz=50.0))
    engine.wait(30)
    assert run.state == RunState.COMPLETED
    assert sink.frames == [f"{run.run_id}:{i}:cam0:color" for i in range(15)]  # every frame, in order
    paused = [e for e in events if e["type"] == "state" and e["to"] == "paused"]
    assert paused and "the spool cannot keep up" in paused[0]["suspended_by"]
    assert "(period 20 ms)" in paused[0]["suspended_by"]


def test_a_stream_that_keeps_its_rate_is_never_suspended(tmp_path):
    engine, _, events, sink = make_engine(tmp_path)
    run = engine.start("stream", Stream(cameras=["cam0"], frames=10, rate_hz=20.0))
    engine.wait(30)
    assert run.state == RunState.COMPLETED and len(sink.frames) == 10
    assert not [e for e in events if e["type"] == "state" and e["to"] == "paused"]
