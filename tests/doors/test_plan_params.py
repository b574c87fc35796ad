"""Plan parameters re-derive what the plan derived (``views`` <-> ``step_deg``, ``frames`` from
``duration_s``) or refuse an inconsistent pair; checked on the actual step angles."""

from __future__ import annotations

import pytest

from agent.__main__ import _plan_with_params
from agent.capture.plans import Stream, TurntableSweep
from agent.config import load_config
from agent.errors import ConfigError, PlanError
from tests.support import sim_rig_toml


def angles(plan) -> list[float]:
    return [round(s.motion["angle_deg"], 6) for s in plan.steps()]


def test_views_re_derives_the_step():
    plan = TurntableSweep(turntable="tt", cameras=["c"], views=24)
    assert angles(plan.with_params({"views": 4})) == [0.0, 90.0, 180.0, 270.0]
    assert angles(plan.with_params({"views": 12}))[:3] == [0.0, 30.0, 60.0]
    assert angles(plan.with_params({"step_deg": 90.0})) == [0.0, 90.0, 180.0, 270.0]


def test_step_re_derives_the_views():
    plan = TurntableSweep(turntable="tt", cameras=["c"], step_deg=45.0)
    assert plan.views == 8
    again = plan.with_params({"step_deg": 120.0})
    assert again.views == 3 and angles(again) == [0.0, 120.0, 240.0]
    assert angles(plan.with_params({"views": 2})) == [0.0, 180.0]


def test_both_given_is_a_partial_sweep_or_refused_when_beyond_a_turn():
    plan = TurntableSweep(turntable="tt", cameras=["c"], views=24)
    assert angles(plan.with_params({"views": 3, "step_deg": 10.0})) == [0.0, 10.0, 20.0]
    with pytest.raises(PlanError, match="more than a full turn"):
        plan.with_params({"views": 12, "step_deg": 60.0})


def test_stream_frames_follow_a_new_duration_or_rate():
    plan = Stream(cameras=["c"], rate_hz=10.0, duration_s=2.0)
    assert plan.frames == 20
    assert plan.with_params({"duration_s": 5.0}).frames == 50
    assert plan.with_params({"rate_hz": 2.0}).frames == 4
    fixed = Stream(cameras=["c"], rate_hz=10.0, frames=7)
    assert fixed.with_params({"rate_hz": 1.0}).frames == 7  # given, not derived: kept


def test_the_cli_param_example_runs_twelve_views_thirty_degrees_apart(tmp_path):
    config = load_config(sim_rig_toml(tmp_path, 7447, views=24))
    spec = _plan_with_params(config, "sweep", ["views=12"])
    assert angles(spec) == [30.0 * i for i in range(12)]
    with pytest.raises(ConfigError, match="views"):
        _plan_with_params(config, "sweep", ["views=NaN"])


def test_an_unrelated_parameter_keeps_the_given_views():
    plan = TurntableSweep(turntable="tt", cameras=["c"], views=6)
    again = plan.with_params({"cameras": ["d"], "start_deg": 5.0})
    assert again.views == 6 and angles(again) == [5.0 + 60.0 * i for i in range(6)]
    partial = TurntableSweep(turntable="tt", cameras=["c"], views=3, step_deg=10.0)
    assert angles(partial.with_params({"views": 5})) == [0.0, 10.0, 20.0, 30.0, 40.0]  # a partial sweep
