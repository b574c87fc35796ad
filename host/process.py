"""``python -m host process RUN_DIR``: pick the pipelines a recorded run calls for and run them.

Two tables decide, and a new plan kind or pipeline is one row in each:

- ``PLAN_KINDS``: the plan kind recorded in the manifest (``plan.kind``) -> which pipelines apply,
  from what the run holds (``RunFacts``: streams, poses, scenes, rigs). A run without a plan kind
  (older recordings, plain files) is detected from its streams; a kind that is in no row is refused
  with one line naming the known ones, never processed with guessed defaults.
- ``PIPELINES``: pipeline name -> the function that processes a run with it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import structlog

from agent.errors import ReconstructionError
from host.runs import RecordedRun, load_run
from host.stage import stage

log = structlog.get_logger("phenorig.process")


@dataclass(frozen=True)
class RunFacts:
    """What a recorded run holds, as far as choosing its pipelines goes."""

    streams: frozenset[str]
    poses: frozenset[str] = frozenset()
    scenes: frozenset[str] = frozenset()
    rigs: frozenset[str] = frozenset()
    plan_kind: str | None = None

    @classmethod
    def of(cls, run: RecordedRun) -> RunFacts:
        frames = run.frames
        return cls(
            streams=frozenset(f["stream"] for f in frames),
            poses=frozenset(k for f in frames for k in (f.get("pose") or {})),
            scenes=frozenset({(f.get("ground_truth") or {}).get("scene") for f in frames} - {None}),
            rigs=frozenset(r for f in frames for r in ("conveyor", "ugv") if r in str(f.get("rig", ""))),
            plan_kind=(run.manifest.get("plan") or {}).get("kind"),
        )


def by_streams(facts: RunFacts) -> list[str]:
    """Pipelines from the streams: stereo pairs (stems with the stems scene), thermal with colour,
    turntable multi-view, an RGB-D stream over a belt (sim scene, or a rig named conveyor*) or along a
    greenhouse row (sim scene, or a rig named ugv*)."""
    streams = facts.streams
    kinds = []
    if {"left", "right"} <= streams:
        kinds.append("stereo")
        if facts.plan_kind == "burst" or "stems" in facts.scenes:
            kinds.append("stems")
    if "thermal" in streams and ({"left", "right"} <= streams or "color" in streams):
        kinds.append("thermal")
    if "color" in streams and "turntable_deg" in facts.poses:
        kinds.append("turntable")
    elif {"color", "depth"} <= streams and "conveyor" in facts.scenes | facts.rigs:
        kinds.append("conveyor")
    elif {"color", "depth"} <= streams and {"greenhouse", "ugv"} & (facts.scenes | facts.rigs):
        kinds.append(
            "mapping"
        )  # a UGV's RGB-D stream along a greenhouse row (sim scene, or a rig named ugv*)
    return kinds


# plan kind recorded in the manifest -> the pipelines that apply (None: no plan kind recorded)
PLAN_KINDS: dict[str | None, Callable[[RunFacts], list[str]]] = {
    None: by_streams,
    "calibration": lambda facts: ["calibration"],  # board views: they only calibrate
    "turntable_sweep": by_streams,
    "gantry_raster": by_streams,
    "burst": by_streams,  # field stereo bursts: stereo and stems
    "stream": by_streams,
    "imported": by_streams,  # a bag or plain files turned into a run (host.bags, host.files)
}


@dataclass
class ProcessOptions:
    """Options ``host process`` passes on to the pipelines that take them."""

    scale_prior: Any = None  # host.scale.ScalePrior for turntable runs without a camera pose


def _calibration(run: RecordedRun, options: ProcessOptions) -> dict[str, Any]:
    from host.calibration_run import process_calibration_run

    return process_calibration_run(run.path)


def _stereo(run: RecordedRun, options: ProcessOptions) -> dict[str, Any]:
    from host.stereo import process_stereo_run

    return process_stereo_run(run.path, None)


def _stems(run: RecordedRun, options: ProcessOptions) -> dict[str, Any]:
    from host.stems import process_stems_run

    return process_stems_run(run.path)


def _thermal(run: RecordedRun, options: ProcessOptions) -> dict[str, Any]:
    from host.thermal import process_thermal_run

    return process_thermal_run(run.path)


def _turntable(run: RecordedRun, options: ProcessOptions) -> dict[str, Any]:
    from host.turntable import TurntableOptions, process_turntable_run

    prior = options.scale_prior or scale_prior_of(run.manifest)
    return process_turntable_run(run.path, TurntableOptions(scale_prior=prior) if prior is not None else None)


def _conveyor(run: RecordedRun, options: ProcessOptions) -> dict[str, Any]:
    from host.conveyor import process_conveyor_run

    return process_conveyor_run(run.path)


def _mapping(run: RecordedRun, options: ProcessOptions) -> dict[str, Any]:
    from host.mapping import process_mapping_run

    return process_mapping_run(run.path)


# pipeline name -> the function that processes a recorded run with it
PIPELINES: dict[str, Callable[[RecordedRun, ProcessOptions], dict[str, Any]]] = {
    "calibration": _calibration,
    "stereo": _stereo,
    "stems": _stems,
    "thermal": _thermal,
    "turntable": _turntable,
    "conveyor": _conveyor,
    "mapping": _mapping,
}


def pipelines_for(facts: RunFacts) -> list[str]:
    """The pipelines a run's plan kind and content call for; an unknown plan kind is refused."""
    chooser = PLAN_KINDS.get(facts.plan_kind)
    if chooser is None:
        known = ", ".join(sorted(k for k in PLAN_KINDS if k is not None))
        raise ReconstructionError(
            f"plan kind {facts.plan_kind!r} has no host pipelines (known: {known}); "
            "name them with --pipelines"
        )
    return chooser(facts)


def run_kind(
    streams: set[str],
    poses: set[str],
    scenes: set[str] | None = None,
    plan_kind: str | None = None,
    rigs: set[str] | None = None,
) -> list[str]:
    """Which pipelines apply (``pipelines_for`` on loose sets, for callers that have no run)."""
    facts = RunFacts(
        frozenset(streams), frozenset(poses), frozenset(scenes or ()), frozenset(rigs or ()), plan_kind
    )
    return pipelines_for(facts)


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
    """Run the pipelines the run calls for (or ``pipelines``, by name). ``scale_prior``
    (host.scale.ScalePrior) overrides the manifest's, for turntable runs without a camera pose."""
    run = load_run(run_dir)
    if not run.frames:
        raise ReconstructionError(f"{run_dir}: the run holds no frames")
    status = run.manifest.get("status")
    facts = RunFacts.of(run)
    if pipelines:
        unknown = set(pipelines) - set(PIPELINES)
        if unknown:
            raise ReconstructionError(f"unknown pipelines {sorted(unknown)}; known: {', '.join(PIPELINES)}")
        kinds = list(pipelines)
    else:
        kinds = pipelines_for(facts)
    if not kinds:
        raise ReconstructionError(
            f"{run_dir}: no pipeline for streams {sorted(facts.streams)} with pose {sorted(facts.poses)}"
        )
    summary: dict[str, Any] = {"run": str(run_dir), "status": status, "pipelines": kinds, "ok": True}
    if status != "complete":
        summary["warning"] = f"the run is {status!r}: products are from the frames that arrived"
    options = ProcessOptions(scale_prior=scale_prior)
    for kind in kinds:
        log.info("processing", run=str(run_dir), pipeline=kind)
        with stage(kind, level="info", run=str(run_dir)):
            summary[kind] = PIPELINES[kind](run, options)
    return summary
