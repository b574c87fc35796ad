"""``python -m host process RUN_DIR``: pick the pipelines a recorded run calls for and run them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import structlog

from agent.errors import ReconstructionError
from host.runs import load_run

log = structlog.get_logger("phenorig.process")


PIPELINES = ("calibration", "stereo", "stems", "thermal", "turntable", "conveyor", "mapping")


def run_kind(
    streams: set[str],
    poses: set[str],
    scenes: set[str] | None = None,
    plan_kind: str | None = None,
    rigs: set[str] | None = None,
) -> list[str]:
    """Which pipelines apply: stereo pairs (stems on field runs: burst plans or the stems scene),
    thermal with colour, turntable multi-view; a calibration run (board views) only calibrates."""
    if plan_kind == "calibration":
        return ["calibration"]
    kinds = []
    if {"left", "right"} <= streams:
        kinds.append("stereo")
        if plan_kind == "burst" or "stems" in (scenes or set()):
            kinds.append("stems")
    if "thermal" in streams and ({"left", "right"} <= streams or "color" in streams):
        kinds.append("thermal")
    if "color" in streams and "turntable_deg" in poses:
        kinds.append("turntable")
    elif {"color", "depth"} <= streams and "conveyor" in (scenes or set()) | (rigs or set()):
        kinds.append("conveyor")  # an RGB-D stream over a belt (sim scene, or a rig named conveyor*)
    elif {"color", "depth"} <= streams and {"greenhouse", "ugv"} & ((scenes or set()) | (rigs or set())):
        kinds.append(
            "mapping"
        )  # a UGV's RGB-D stream along a greenhouse row (sim scene, or a rig named ugv*)
    return kinds


def scale_prior_of(manifest: dict):
    """The turntable scale prior a run's manifest states (``plan.scale_prior`` or ``config.scale_prior``:
    a dict of host.scale.ScalePrior fields, or its text form ``pot=0.12x0.10,marker=0.03``); None if none."""
    from host.scale import ScalePrior, parse_scale_prior

    for section in ("plan", "config"):
        value = (manifest.get(section) or {}).get("scale_prior")
        if isinstance(value, str):
            return parse_scale_prior(value)
        if isinstance(value, dict):
            return ScalePrior(**value)
    return None


def process_run(run_dir: Path, pipelines: list[str] | None = None, scale_prior=None) -> dict[str, Any]:
    """``scale_prior`` (host.scale.ScalePrior) overrides the manifest's, for turntable runs without a
    camera pose."""
    run = load_run(run_dir)
    if not run.frames:
        raise ReconstructionError(f"{run_dir}: the run holds no frames")
    status = run.manifest.get("status")
    streams = {f["stream"] for f in run.frames}
    poses = {k for f in run.frames for k in (f.get("pose") or {})}
    scenes = {(f.get("ground_truth") or {}).get("scene") for f in run.frames} - {None}
    rigs = {r for f in run.frames for r in ("conveyor", "ugv") if r in str(f.get("rig", ""))}
    kinds = run_kind(streams, poses, scenes, (run.manifest.get("plan") or {}).get("kind"), rigs)
    if pipelines:
        unknown = set(pipelines) - set(PIPELINES)
        if unknown:
            raise ReconstructionError(f"unknown pipelines {sorted(unknown)}; known: {', '.join(PIPELINES)}")
        kinds = list(pipelines)
    if not kinds:
        raise ReconstructionError(
            f"{run_dir}: no pipeline for streams {sorted(streams)} with pose {sorted(poses)}"
        )
    summary: dict[str, Any] = {"run": str(run_dir), "status": status, "pipelines": kinds, "ok": True}
    if status != "complete":
        summary["warning"] = f"the run is {status!r}: products are from the frames that arrived"
    for kind in kinds:
        log.info("processing", run=str(run_dir), pipeline=kind)
        if kind == "calibration":
            from host.calibration_run import process_calibration_run

            summary["calibration"] = process_calibration_run(run.path)
        elif kind == "stereo":
            from host.stereo import process_stereo_run

            summary["stereo"] = process_stereo_run(run.path, None)
        elif kind == "stems":
            from host.stems import process_stems_run

            summary["stems"] = process_stems_run(run.path)
        elif kind == "thermal":
            from host.thermal import process_thermal_run

            summary["thermal"] = process_thermal_run(run.path)
        elif kind == "turntable":
            from host.turntable import TurntableOptions, process_turntable_run

            prior = scale_prior or scale_prior_of(run.manifest)
            options = TurntableOptions(scale_prior=prior) if prior is not None else None
            summary["turntable"] = process_turntable_run(run.path, options)
        elif kind == "conveyor":
            from host.conveyor import process_conveyor_run

            summary["conveyor"] = process_conveyor_run(run.path)
        elif kind == "mapping":
            from host.mapping import process_mapping_run

            summary["mapping"] = process_mapping_run(run.path)
    return summary
