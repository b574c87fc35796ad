"""A gantry alarm from the GRBL emulator mid-raster: the run faults at once, names the gantry and the
cause, motion is stopped (nothing left in the planner) and the strobe is off."""

from __future__ import annotations

import uuid

from agent.capture.engine import RunEngine, RunState
from agent.capture.journal import Journal
from agent.capture.plans import GantryRaster
from agent.drivers.fake_firmware.base import board
from agent.drivers.grbl import GrblGantry, GrblGantryOptions
from tests.engine.fakes import FakeCamera, FakeStrobe, RecordingSink, wait_for


def test_gantry_alarm_mid_raster_faults_the_run_and_stops_motion(tmp_path):
    url = f"grblsim://engine-{uuid.uuid4().hex[:8]}?time_scale=0.01"
    gantry = GrblGantry(
        "gantry",
        GrblGantryOptions(
            port=url,
            max_travel_mm=(600.0, 400.0, 150.0),
            steps_per_mm=(80.0, 80.0, 400.0),
            time_scale=0.01,
            status_poll_s=0.01,
            status_timeout_s=0.3,
            reply_timeout_s=0.5,
            banner_timeout_s=0.5,
            timeout_margin_s=1.0,
            feed_mm_min=6000.0,
        ),
    )
    gantry.open()
    emu = board(url)
    strobe = FakeStrobe()

    class ArmingCamera(FakeCamera):
        def grab(self, trigger, timeout):
            fs = super().grab(trigger, timeout)
            if self.grabs == 2:  # after target 2's frame: hard limit halfway through the next move
                emu.faults.alarm_mid_move = 1
            return fs

    devices = {"gantry": gantry, "cam0": ArmingCamera(), "strobe": strobe}
    events: list[dict] = []
    on_event = events.append

    sink = RecordingSink()
    engine = RunEngine("rig", devices, sink, on_event, journal=Journal(tmp_path), poll_s=0.01)
    plan = GantryRaster(
        gantry="gantry",
        cameras=["cam0"],
        strobe="strobe",
        origin=(50, 50, 20),
        spacing=(100, 100),
        counts=(3, 2),
        settle_s=0.0,
    )
    try:
        run = engine.start("raster", plan)
        engine.wait(30)
        assert run.state == RunState.FAULTED
        [fault] = [e for e in events if e.get("to") == "faulted"]
        assert fault["device"] == "gantry" and "Hard limit" in fault["error"], fault["error"]
        assert len(sink.frames) == 2 and run.next_step == 2  # steps 0 and 1 done, nothing after the alarm
        wait_for(lambda: emu.segment is None and not emu.planner, 3.0, "motion to stop")
        assert not strobe.lit and strobe.offs >= 1
        [journaled] = [r for r in Journal(tmp_path).runs() if r.run_id == run.run_id]
        assert journaled.state == "faulted" and journaled.completed_steps == {0, 1}
    finally:
        gantry.safe()
        gantry.close()


def _sim_gantry_engine(tmp_path, camera):
    from agent.drivers.sim.gantry import SimGantry, SimGantryOptions

    gantry = SimGantry("gantry", SimGantryOptions(speed_mm_s=2000.0, settle_s=0.0, time_scale=0.05))
    gantry.open()
    devices = {"gantry": gantry, "cam0": camera}
    events: list[dict] = []
    engine = RunEngine("rig", devices, RecordingSink(), events.append, journal=Journal(tmp_path), poll_s=0.01)
    return gantry, engine, events


def test_aborted_raster_parks_the_gantry_out_of_the_way(tmp_path):
    camera = FakeCamera()
    gantry, engine, _ = _sim_gantry_engine(tmp_path, camera)
    plan = GantryRaster(
        gantry="gantry",
        cameras=["cam0"],
        origin=(50, 50, 20),
        spacing=(100, 100),
        counts=(3, 3),
        settle_s=0.5,
        park_mm=(0.0, 450.0, 0.0),
    )
    run = engine.start("raster", plan)
    wait_for(lambda: camera.grabs >= 1, 10, "the first capture")
    engine.abort("user")
    engine.wait(10)
    assert run.state == RunState.ABORTED
    assert gantry.position() == (0.0, 450.0, 0.0)


def test_faulted_raster_is_not_parked(tmp_path):
    class FailingCamera(FakeCamera):
        def grab(self, trigger, timeout):
            from agent.errors import DeviceError

            raise DeviceError(self.name, "sensor overheated")

    gantry, engine, _ = _sim_gantry_engine(tmp_path, FailingCamera())
    plan = GantryRaster(
        gantry="gantry",
        cameras=["cam0"],
        origin=(50, 50, 20),
        spacing=(100, 100),
        counts=(2, 1),
        settle_s=0.0,
        park_mm=(0.0, 450.0, 0.0),
        home_first=False,
    )
    run = engine.start("raster", plan)
    engine.wait(10)
    assert run.state == RunState.FAULTED
    assert gantry.position() == (50.0, 50.0, 20.0)  # stopped where it was, not moved after a fault
