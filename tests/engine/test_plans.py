"""Plans expand up front into their steps; schedules compute their slots."""

from __future__ import annotations

from datetime import datetime

import pytest

from agent.capture.plans import (
    Burst,
    GantryRaster,
    Schedule,
    Stream,
    TurntableSweep,
    plan_from_dict,
    steps_digest,
)
from agent.capture.schedule import Scheduler, due_slot, next_slot, slots_of_day
from agent.config import parse_config
from agent.errors import ConfigError, PlanError


def test_sweep_with_elevation_passes_by_tilt_and_by_camera():
    plan = TurntableSweep(
        turntable="tt",
        views=4,
        cameras=["low"],
        passes=2,
        pass_cameras=[["low"], ["high"]],
        tilt="tilt",
        tilt_deg=[0.0, 30.0],
        settle_s=0.5,
    )
    steps = plan.steps()
    assert len(steps) == 8 and [s.index for s in steps] == list(range(8))
    assert [s.motion["angle_deg"] for s in steps[:4]] == [0, 90, 180, 270]
    assert [s.cameras for s in steps] == [("low",)] * 4 + [("high",)] * 4
    assert steps[0].aux_motion == {"device": "tilt", "angle_deg": 0.0}
    assert steps[5].aux_motion == {"device": "tilt", "angle_deg": 30.0}
    with pytest.raises(ValueError, match="one angle per pass"):
        TurntableSweep(turntable="tt", views=4, cameras=["c"], passes=2, tilt="t", tilt_deg=[0.0])
    assert TurntableSweep(turntable="tt", step_deg=30, cameras=["c"]).views == 12


def test_gantry_raster_grid_is_serpentine():
    plan = GantryRaster(gantry="g", cameras=["c"], origin=(10, 20, 5), spacing=(100, 50), counts=(3, 2))
    xy = [(s.motion["x"], s.motion["y"]) for s in plan.steps()]
    assert xy == [(10, 20), (110, 20), (210, 20), (210, 70), (110, 70), (10, 70)]
    explicit = GantryRaster(gantry="g", cameras=["c"], targets=[(1, 2, 3), (4, 5, 6)])
    assert [s.motion["z"] for s in explicit.steps()] == [3, 6]


def test_stream_and_burst_steps_are_timed():
    stream = Stream(cameras=["c"], rate_hz=20, duration_s=0.5)
    assert len(stream.steps()) == 10 and stream.steps()[3].at_s == pytest.approx(0.15)
    burst = Burst(cameras=["l", "r"], strobe="s", frames=4, rate_hz=10, bursts=2, interval_s=5)
    steps = burst.steps()
    assert [round(s.at_s, 3) for s in steps] == [0, 0.1, 0.2, 0.3, 5.4, 5.5, 5.6, 5.7]
    assert all(s.strobe == "s" and s.cameras == ("l", "r") for s in steps)
    with pytest.raises(ValueError):
        Burst(cameras=["c"], frames=3)  # strobe-synchronised: a strobe is required


def test_plans_round_trip_for_the_journal_and_parameters_are_validated():
    plan = TurntableSweep(turntable="tt", views=6, cameras=["c"])
    again = plan_from_dict(plan.model_dump(mode="json"))
    assert steps_digest(again.steps()) == steps_digest(plan.steps())
    assert steps_digest(plan.with_params({"views": 7}).steps()) != steps_digest(plan.steps())
    with pytest.raises(PlanError, match="views: unknown parameter|views"):
        plan.with_params({"views": -1})
    with pytest.raises(PlanError, match="bogus: unknown parameter"):
        plan.with_params({"bogus": 1})


def test_schedules_parse_from_toml_and_have_no_steps_of_their_own():
    cfg = parse_config(
        {
            "rig": {"id": "g"},
            "devices": {"cam": {"driver": "sim.camera"}},
            "plans": {
                "snap": {"kind": "stream", "cameras": ["cam"], "frames": 1},
                "daily": {
                    "kind": "schedule",
                    "plan": "snap",
                    "every_min": 20,
                    "window_start": "08:00",
                    "window_end": "17:00",
                },
            },
        }
    )
    assert isinstance(cfg.plans["daily"], Schedule)
    with pytest.raises(PlanError, match="no steps of its own"):
        cfg.plans["daily"].steps()
    with pytest.raises(ConfigError, match="window_end must be after"):
        parse_config(
            {
                "rig": {"id": "g"},
                "devices": {"cam": {"driver": "sim.camera"}},
                "plans": {
                    "x": {
                        "kind": "schedule",
                        "plan": "p",
                        "every_min": 5,
                        "window_start": "18:00",
                        "window_end": "08:00",
                    }
                },
            }
        )


def test_schedule_slots_inside_the_daily_window():
    spec = Schedule(plan="p", every_min=20, window_start="08:00", window_end="17:00")
    day = datetime(2026, 6, 1)
    assert due_slot(spec, day.replace(hour=7, minute=59), None) is None
    assert due_slot(spec, day.replace(hour=8, minute=5), None) == day.replace(hour=8)
    assert due_slot(spec, day.replace(hour=8, minute=19), day.replace(hour=8, minute=1)) is None
    assert due_slot(spec, day.replace(hour=8, minute=45), day.replace(hour=8, minute=1)) == day.replace(
        hour=8, minute=40
    )  # missed 08:20 while off: run once for the latest slot
    assert next_slot(spec, day.replace(hour=16, minute=59)) == day.replace(hour=17)
    assert next_slot(spec, day.replace(hour=17, minute=1)) == datetime(2026, 6, 2, 8, 0)
    slots = slots_of_day(spec, day)  # 08:00, 08:20 ... 17:00: 27 intervals, 28 runs a day
    assert len(slots) == 28 and slots[-1] == day.replace(hour=17)


def test_scheduler_starts_due_runs_and_survives_a_restart(tmp_path):
    spec = Schedule(plan="snap", every_min=30, window_start="08:00", window_end="17:00")
    now = {"t": datetime(2026, 6, 1, 9, 5)}
    started = []
    busy = {"on": False}

    def start_plan(name, params):
        started.append(name)
        return {"run_id": f"run{len(started)}"}

    def make() -> Scheduler:
        return Scheduler(
            {"daily": spec},
            tmp_path / "schedules.json",
            start_plan,
            lambda: busy["on"],
            clock=lambda: now["t"],
        )

    sched = make()
    assert sched.tick() == ["run1"] and sched.tick() == []  # the 09:00 slot, once
    now["t"] = datetime(2026, 6, 1, 9, 31)
    busy["on"] = True
    assert sched.tick() == []  # the engine is busy: wait
    busy["on"] = False
    sched = make()  # a reboot: the state file says 09:00 was served; 09:30 is due
    assert sched.tick() == ["run2"]
    sched = make()
    assert sched.tick() == [] and sched.status()["daily"]["last_run"] == "run2"
    sched.activate("daily", False)
    now["t"] = datetime(2026, 6, 1, 10, 1)
    assert make().tick() == []  # deactivation survives the restart too
