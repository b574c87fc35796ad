"""A ``host process`` summary (plus the run's manifest) -> catalogue trait rows.

One row per (pipeline, item, trait): ``item`` is "" for a whole-run trait (a turntable plant's height,
a gantry run's mean CWSI), ``step<N>`` for one capture of a gantry run, ``stem<N>`` / ``tuber<N>`` for
one object. Each row carries the trustworthy flag and quality of the result it came from; a value that
is not a finite number is stored as NULL with ``trustworthy`` false and the reason in its quality.
"""

from __future__ import annotations

import datetime as dt
import json
import math
from dataclasses import dataclass
from typing import Any

# unit by the trait's name ending, longest first (the pipelines name their traits with their unit)
_UNIT_SUFFIXES = (
    ("_m3", "m3"),
    ("_m2", "m2"),
    ("_mm", "mm"),
    ("_ml", "ml"),
    ("_mps", "m/s"),
    ("_deg", "deg"),
    ("_px", "px"),
    ("_m", "m"),
    ("_c", "degC"),
    ("_s", "s"),
)
_COUNTS = {"points", "stems", "pairs", "tuber_count", "trustworthy_count", "processed", "failed"}


def unit_of(trait: str) -> str:
    if trait in _COUNTS:
        return "count"
    for suffix, unit in _UNIT_SUFFIXES:
        if trait.endswith(suffix):
            return unit
    return "1"  # ratios and indices (CWSI, sphericity, aspect ratio): dimensionless


@dataclass(frozen=True)
class TraitRow:
    rig: str
    run_id: str
    pipeline: str
    item: str
    trait: str
    plant_id: str | None
    time_utc: str
    plan: str | None
    value: float | None
    unit: str
    trustworthy: bool
    quality: str  # JSON: the checks the result passed/failed, with figures, as the pipeline gave them

    def as_tuple(self) -> tuple[Any, ...]:
        return tuple(getattr(self, c) for c in COLUMNS)


COLUMNS = (
    "rig",
    "run_id",
    "pipeline",
    "item",
    "trait",
    "plant_id",
    "time_utc",
    "plan",
    "value",
    "unit",
    "trustworthy",
    "quality",
)


def run_time_utc(manifest: dict[str, Any], frames: list[dict[str, Any]] | None = None) -> str:
    """When the run was captured: the agent's start, else the first frame's capture time, else when
    the recorder created it; never the processing time (a run processed a week late keeps its day)."""
    ns = manifest.get("started_ns") or manifest.get("created_ns")
    if not isinstance(ns, int) and frames:
        stamps = [f.get("capture_ns") for f in frames if isinstance(f.get("capture_ns"), int)]
        ns = min(stamps) if stamps else None
    if not isinstance(ns, int) or isinstance(ns, bool):
        raise ValueError("the run states no capture time (manifest started_ns/created_ns, frame capture_ns)")
    return dt.datetime.fromtimestamp(ns / 1e9, tz=dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def plan_of(manifest: dict[str, Any]) -> str | None:
    plan = manifest.get("plan")
    name = manifest.get("plan_name") or (plan.get("name") if isinstance(plan, dict) else plan)
    return str(name) if name is not None else None


def plant_of(manifest: dict[str, Any], step: Any = None) -> str | None:
    """The plant a step (or the whole run) shows: the position map's entry for that step, else the
    run's label (``plant_id``, read from a QR/ArUco label by agent.capture.plant_identity)."""
    by_step = manifest.get("plant_ids") or {}
    if step is not None and str(step) in by_step:
        return str(by_step[str(step)])
    plant = manifest.get("plant_id")
    return str(plant) if plant is not None else None


def _number(value: Any) -> float | None | str:
    """A finite float, None for "not a number here", or "skip" for a non-scalar value."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return "skip"
    value = float(value)
    return value if math.isfinite(value) else None


def _items(pipeline: str, result: dict[str, Any]) -> list[tuple[str, Any, dict, bool, Any]]:
    """(item, step, traits, trustworthy, quality) for each result a pipeline's summary holds."""
    trust = bool(result.get("trustworthy", False))
    if pipeline == "thermal":
        out = [
            ("", None, {"mean_canopy_cwsi": result.get("mean_canopy_cwsi")}, trust, {"ok": result.get("ok")})
        ]
        for cap in result.get("captures") or []:
            if cap.get("error"):
                traits = {"canopy_cwsi": math.nan}
                quality: Any = {"error": cap["error"]}
            else:
                traits = {
                    k: cap.get(k) for k in ("canopy_cwsi", "canopy_mean_temp_c", "air_temp_c", "t_wet_c")
                }
                quality = {
                    "flags": cap.get("flags"),
                    "reasons": cap.get("reasons"),
                    "checks": cap.get("quality"),
                }
            out.append(
                (f"step{cap.get('step')}", cap.get("step"), traits, bool(cap.get("trustworthy")), quality)
            )
        return out
    if pipeline == "conveyor":
        out = [
            (
                "",
                None,
                {k: result.get(k) for k in ("tuber_count", "trustworthy_count")},
                trust,
                result.get("quality"),
            )
        ]
        for k, tuber in enumerate(result.get("tubers") or [], 1):
            traits = {
                n: v for n, v in tuber.items() if n not in ("tuber", "track_id") and not n.startswith("truth")
            }
            out.append((f"tuber{k}", None, traits, bool(tuber.get("trustworthy")), tuber.get("quality")))
        return out
    if pipeline == "stems":
        out = [("", None, {"stems": result.get("stems")}, trust, {"failures": result.get("failures")})]
        for k, diameter in enumerate(result.get("diameters_mm") or [], 1):
            out.append(
                (
                    f"stem{k}",
                    None,
                    {"diameter_mm": diameter},
                    trust,
                    {"untrustworthy": result.get("untrustworthy")},
                )
            )
        return out
    traits = result.get("traits")
    if isinstance(traits, dict):  # turntable, and any pipeline that reports a flat traits dict
        return [("", None, traits, trust, result.get("quality"))]
    return []


def rows_from_summary(
    summary: dict[str, Any], manifest: dict[str, Any], frames: list[dict[str, Any]] | None = None
) -> list[TraitRow]:
    """Every trait a processed run's summary reports, ready for the catalogue."""
    rig, run_id = str(manifest["rig"]), str(manifest["run_id"])
    time_utc, plan = run_time_utc(manifest, frames), plan_of(manifest)
    rows: list[TraitRow] = []
    for pipeline in summary.get("pipelines") or []:
        result = summary.get(pipeline)
        if not isinstance(result, dict):
            continue
        for item, step, traits, trustworthy, quality in _items(pipeline, result):
            for trait, raw in sorted(traits.items()):
                value = _number(raw)
                if value == "skip":
                    continue
                ok, q = trustworthy, quality
                if value is None:
                    ok, q = False, {"reason": f"{trait} is not a finite number ({raw!r})", "checks": quality}
                rows.append(
                    TraitRow(
                        rig, run_id, pipeline, item, trait, plant_of(manifest, step), time_utc, plan,
                        value, unit_of(trait), ok, json.dumps(q, default=str, sort_keys=True),
                    )
                )  # fmt: skip
    return rows
