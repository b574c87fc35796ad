"""host.process: one table from the manifest's plan kind to the pipelines; an unknown kind is refused."""

from __future__ import annotations

import json

import pytest

from agent.errors import ReconstructionError
from host import process
from host.__main__ import main
from host.process import PIPELINES, PLAN_KINDS, RunFacts, pipelines_for, process_run, run_kind


def _run(tmp_path, plan: dict | None, streams=("left", "right"), pose=None, name="r1"):
    run = tmp_path / "rig" / name
    (run / "frames").mkdir(parents=True)
    lines = [
        {"rig": "rig", "camera": "cam", "stream": s, "step": 0, "file": f"frames/{s}.png", "pose": pose or {}}
        for s in streams
    ]
    (run / "frames.jsonl").write_text("\n".join(json.dumps(x) for x in lines))
    manifest = {"status": "complete", **({"plan": plan} if plan is not None else {})}
    (run / "manifest.json").write_text(json.dumps(manifest))
    return run


def test_every_plan_kind_of_the_agent_has_a_row():
    from typing import get_args

    from agent.capture import plans

    kinds = set()
    for model in get_args(get_args(plans.PlanSpec)[0]):  # the discriminated union of plan models
        kinds |= set(get_args(model.model_fields["kind"].annotation))
    kinds -= {"schedule"}  # a schedule starts other plans; its runs record theirs
    assert kinds and kinds <= set(PLAN_KINDS), f"plan kinds without a host row: {kinds - set(PLAN_KINDS)}"


def test_the_table_chooses():
    stereo = RunFacts(frozenset({"left", "right"}))
    assert pipelines_for(stereo) == ["stereo"]
    assert pipelines_for(RunFacts(frozenset({"left", "right"}), plan_kind="burst")) == ["stereo", "stems"]
    assert pipelines_for(RunFacts(frozenset({"left", "right"}), plan_kind="calibration")) == ["calibration"]
    turntable = RunFacts(
        frozenset({"color"}), poses=frozenset({"turntable_deg"}), plan_kind="turntable_sweep"
    )
    assert pipelines_for(turntable) == ["turntable"]
    gantry = RunFacts(frozenset({"left", "right", "thermal"}), plan_kind="gantry_raster")
    assert pipelines_for(gantry) == ["stereo", "thermal"]
    assert run_kind({"color", "depth"}, set(), {"conveyor"}, "stream") == ["conveyor"]
    with pytest.raises(ReconstructionError, match="plan kind 'warp_drive' has no host pipelines"):
        pipelines_for(RunFacts(frozenset({"left", "right"}), plan_kind="warp_drive"))


def test_an_unknown_plan_kind_is_one_clear_line(tmp_path, capsys):
    run = _run(tmp_path, {"kind": "warp_drive"})
    assert main(["process", str(run)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: process: plan kind 'warp_drive' has no host pipelines")
    assert "--pipelines" in err[0]
    assert not (run / "products").exists()  # nothing was started


def test_a_new_row_is_all_a_new_kind_needs(tmp_path, monkeypatch):
    seen = []

    def fake_pipeline(run, options):
        seen.append(run.path)
        return {"trustworthy": True}

    monkeypatch.setitem(PIPELINES, "mapping", fake_pipeline)
    monkeypatch.setitem(PLAN_KINDS, "ugv_drive", lambda facts: ["mapping"])
    run = _run(tmp_path, {"kind": "ugv_drive"}, streams=("color", "depth"))
    summary = process_run(run)
    assert summary["pipelines"] == ["mapping"] and summary["mapping"] == {"trustworthy": True}
    assert seen == [run]


def test_a_pipeline_error_names_its_stage(tmp_path, monkeypatch, capsys):
    def broken(run, options):
        raise ReconstructionError("SGBM found no disparity")

    monkeypatch.setitem(process.PIPELINES, "stereo", broken)
    run = _run(tmp_path, None)
    assert main(["process", str(run)]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        "error: process: [stereo] SGBM found no disparity"
    )
