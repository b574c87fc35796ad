"""Plans talk to the engine through ``plan_kinds.PlanKind``: sizes, moved devices, typed actions.

A kind that does not implement the interface is refused when it is registered; a new kind that does
runs in the unchanged engine, its prologue and epilogue executed as typed actions.
"""

from __future__ import annotations

from typing import Literal

import pytest
from pydantic import BaseModel

from agent.capture import plan_kinds
from agent.capture.engine import RunEngine, RunState
from agent.capture.plan_kinds import PLAN_KINDS, Configure, Home, Park, Rotate, register_plan_kind
from agent.capture.plans import GantryRaster, Step, TurntableSweep, _Plan
from tests.doors.test_numeric_policy import PLANS
from tests.engine.fakes import FakeCamera, FakeStrobe, FakeTurntable, RecordingSink


@pytest.fixture
def kinds(monkeypatch):
    """Register test kinds into a copy, so no other test sees them."""
    monkeypatch.setattr(plan_kinds, "PLAN_KINDS", dict(PLAN_KINDS))
    return plan_kinds.PLAN_KINDS


def test_a_model_without_the_interface_fails_at_registration(kinds):
    class Wander(BaseModel):
        kind: Literal["wander"] = "wander"

        def steps(self) -> list[Step]:
            return []

    with pytest.raises(
        TypeError, match=r"Wander does not implement the plan interface: size\(\): not implemented"
    ):
        register_plan_kind(Wander)
    assert "wander" not in kinds


def test_a_plan_subclass_that_forgets_its_size_and_motion_fails_at_registration(kinds):
    class Hover(_Plan):
        kind: Literal["hover"] = "hover"

        def steps(self) -> list[Step]:
            return []

    with pytest.raises(TypeError) as err:
        register_plan_kind(Hover)
    assert "size(): not implemented" in str(err.value)
    assert "moved_devices(): not implemented" in str(err.value)


def test_a_kind_needs_a_literal_kind_and_a_name_of_its_own(kinds):
    class NoKind(_Plan):
        def size(self) -> int:
            return 0

        def steps(self) -> list[Step]:
            return []

        def moved_devices(self) -> tuple[str, ...]:
            return ()

    with pytest.raises(TypeError, match="needs a field kind"):
        register_plan_kind(NoKind)

    class Twin(NoKind):
        kind: Literal["stream"] = "stream"

    with pytest.raises(TypeError, match="'stream' is registered twice"):
        register_plan_kind(Twin)


def test_a_wrong_signature_is_named(kinds):
    class Sloppy(GantryRaster):
        kind: Literal["sloppy"] = "sloppy"

        def with_params(self):  # type: ignore[override]
            return self

    with pytest.raises(TypeError, match=r"with_params\(\): has no parameter 'params'"):
        register_plan_kind(Sloppy)


@pytest.mark.parametrize("kind", sorted(k for k in PLANS if k != "schedule"))
def test_size_is_the_number_of_steps_without_building_them(kind):
    plan = PLAN_KINDS[kind].model_validate(PLANS[kind])
    assert plan.size() == len(plan.steps())


def test_gantry_actions_home_first_home_last_and_park_after_abort():
    plan = GantryRaster(gantry="g", cameras=["cam"], exposure_us=500, home_on_abort=True, park_mm=(10, 20, 0))
    assert plan.moved_devices() == ("g",)
    assert plan.prologue() == [Configure("cam", 500), Home("g")]
    assert plan.epilogue() == [Home("g")]
    assert plan.abort_steps() == [Home("g"), Park("g", 10, 20, 0)]
    quiet = GantryRaster(gantry="g", cameras=["cam"], home_first=False, return_home=False)
    assert quiet.prologue() == quiet.epilogue() == quiet.abort_steps() == []


def test_sweep_configures_the_cameras_of_its_passes_and_homes_the_table():
    plan = TurntableSweep(
        turntable="tt", views=2, cameras=["a"], passes=2, pass_cameras=[["a"], ["b"]], exposure_us=100
    )
    assert plan.prologue() == [Configure("a", 100), Configure("b", 100)]
    assert plan.epilogue() == [Home("tt")]
    assert plan.trigger_rate_hz() is None and plan.acceptor() is None


def test_a_new_kind_runs_in_the_unchanged_engine(kinds, tmp_path):
    @register_plan_kind
    class Wobble(_Plan):
        """Two views, with the table turned to 45 deg before them and parked at 0 after."""

        kind: Literal["wobble"] = "wobble"
        table: str

        def size(self) -> int:
            return 2

        def steps(self) -> list[Step]:
            return [
                Step(index=i, motion=None, settle_s=0.0, cameras=tuple(self.cameras), label=f"w{i}")
                for i in range(2)
            ]

        def moved_devices(self) -> tuple[str, ...]:
            return (self.table,)

        def prologue(self):
            return [Rotate(self.table, 45.0)]

        def epilogue(self):
            return [Rotate(self.table, 0.0)]

    table = FakeTurntable()
    devices = {"tt": table, "cam0": FakeCamera(), "strobe": FakeStrobe()}
    engine = RunEngine("rig", devices, RecordingSink(), lambda e: None, grab_timeout_s=1.0, poll_s=0.01)
    run = engine.start("wobble", Wobble(table="tt", cameras=["cam0"]))
    engine.wait(10)
    assert run.state == RunState.COMPLETED
    assert table.moves == [45.0, 0.0]


def test_the_engine_reads_plans_only_through_the_interface():
    """No getattr/hasattr on a plan anywhere in the engine (the acceptance line of issue 14)."""
    import ast
    import inspect as py_inspect

    import agent.capture.engine as engine_module

    tree = ast.parse(py_inspect.getsource(engine_module))
    probes = [
        ast.unparse(node)
        for node in ast.walk(tree)
        if isinstance(node, ast.Call)
        and isinstance(node.func, ast.Name)
        and node.func.id in ("getattr", "hasattr")
        and "plan" in ast.unparse(node.args[0])
    ]
    assert probes == []
