"""host.stage: a stage names itself in errors (the CLI prints it) and times itself."""

from __future__ import annotations

import sys
import time
import types

import pytest

from agent.errors import ReconstructionError
from host.__main__ import DELEGATED, main
from host.stage import current_stage, stage, stage_of


def test_times_into_the_dict_and_nests():
    timings: dict[str, float] = {}
    with stage("sfm", timings) as outer:
        assert current_stage() == "sfm"
        with stage("mapping", timings, key="mapping_s") as inner:
            assert current_stage() == "sfm/mapping"
            time.sleep(0.02)
        assert current_stage() == "sfm"
    assert current_stage() is None
    assert inner.path == "sfm/mapping"
    assert timings["mapping_s"] >= 0.015
    assert timings["sfm"] >= timings["mapping_s"]
    assert outer.seconds == timings["sfm"]


def test_error_keeps_its_type_and_names_the_innermost_stage():
    timings: dict[str, float] = {}
    with pytest.raises(ReconstructionError) as caught:
        with stage("turntable", timings):
            with stage("sfm/mapping", timings):
                raise ReconstructionError("only 2 images registered")
    assert stage_of(caught.value) == "turntable/sfm/mapping"
    assert set(timings) == {"turntable", "sfm/mapping"}  # a failed stage is timed too
    assert current_stage() is None
    with pytest.raises(ValueError) as plain:
        with stage("masks"):
            int("x")
    assert stage_of(plain.value) == "masks"
    assert stage_of(ValueError("outside")) is None


def test_a_stage_needs_a_name():
    with pytest.raises(ValueError):
        with stage(""):
            pass


def test_the_cli_boundary_prints_the_stage(monkeypatch, capsys):
    module = types.ModuleType("_stage_cli_probe")

    def run(argv: list[str]) -> int:
        with stage("probe/fit"):
            raise ReconstructionError("too few points")

    module.run = run
    monkeypatch.setitem(sys.modules, "_stage_cli_probe", module)
    monkeypatch.setitem(DELEGATED, "probe", ("_stage_cli_probe", "run", "a probe"))
    assert main(["probe"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "error: probe: [probe/fit] too few points"


def test_a_qualified_stage_inside_its_own_pipeline_is_not_repeated():
    with stage("thermal"):
        with stage("thermal/run"):
            with stage("thermal/registration"):
                with stage("features") as inner:
                    assert current_stage() == "thermal/registration/features"
    assert inner.path == "thermal/registration/features"
