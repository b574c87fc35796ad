"""Canopy CWSI on randomised gantry captures: error against the scene's truth, and whether each result
outside the goal was flagged.

    python bench/robustness/thermal.py               # tuning seeds, then the report seeds
    python bench/robustness/thermal.py --quick       # 640x360 colour, fewer seeds

Each seed renders the ``canopy`` scene with ``varied=True`` (pots of 8-18 cm, leaves 2-30 cm above
them, any soil and leaf shade, air 15-35 degC, references anywhere along the far edge) from the
gantry's stereo pair (60 mm baseline) and a thermal camera mounted 12-20 cm from the colour camera in
any direction, toed in and off by up to 3 degrees (``varied_thermal_mount``). The host believes a
calibration that is off from the true mount by a random drift (up to 0.4 degrees and 3 mm, as after a
knock) and runs ``host.thermal.process_capture``. Goal: |CWSI - truth| <= 0.015, or the capture
flagged (``trustworthy: false`` or refused with a reason); a refusal counts as outside the goal (and
flagged) in the within-goal share. The table shows each seed's mount (offset, angle between the two
optical axes: toe-in plus bracket error) and canopy height (top leaf above the floor).

What "canopy CWSI" is compared with. A thermal camera looking down sees the top layer of the canopy
and nothing under it; the CWSI of Idso and Jones is defined on the canopy temperature such a sensor
measures. So the truth is the **visible canopy**: the true temperatures of the leaf surface the colour
camera sees, each pixel weighted by its footprint (depth^2), with the scene's true references
(``visible_truth_cwsi``; the host reports the same quantity, an area mean of the canopy the colour
camera sees). The scene's own ``canopy_cwsi`` (area mean over every leaf, hidden ones included) is
shown beside it (``all leaves``) with its own acceptance line: leaves hidden under leaves cannot be
measured from above, and how far they sit from the visible mean depends only on which leaves the
scene stacked (up to 0.010 CWSI on the seeds we looked at), so it is reported, not hidden.

Seeds: ``TUNING_SEEDS`` were looked at while the host changed; of ``REPORT_SEEDS`` (the set the last
figures were published on) seed 2017 was diagnosed for the area-weighted mean, so they are no longer
unseen; ``FRESH_SEEDS`` (3000-3019, ``bench.robustness.seeds``) were first run after the change.
``run(seeds, quick=False) -> rows`` and ``summarise(rows, title) -> figures`` are what
``bench/robustness_bench.py`` calls.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "2")

import numpy as np  # noqa: E402
import structlog  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


from agent.drivers.sim.thermal import (  # noqa: E402
    SimThermalCameraOptions,
    calibration_records,
    render_gantry_capture,
    thermal_from_colour_matrix,
    varied_thermal_mount,
)
from agent.errors import ReconstructionError  # noqa: E402
from bench.robustness.seeds import (  # noqa: E402
    add_seed_arguments,
    chosen_fresh_seeds,
    chosen_seeds,
    save_rows,
)
from host.thermal import FusionGeometry, ThermalConfig, process_capture  # noqa: E402

# 1000-1019 were the first report seeds; two unflagged failures there (a sandy soil taken for canopy)
# led to the floor-plane rule and the coverage checks, so they count as tuning seeds from then on;
# the area-weighted mean's limits were set on these 26 seeds alone
TUNING_SEEDS = list(range(100, 106)) + list(range(1000, 1020))
REPORT_SEEDS = list(range(2000, 2020))
GOAL = 0.015
PIPELINE = "thermal_cwsi"
# the self-check figures each row carries (``quality`` of the capture)
CHECK_FIGURES = (
    "canopy_area_measured",
    "area_weighting_shift_cwsi",
    "mixed_pixel_shift_cwsi",
    "occluded_in_thermal_share",
)


def visible_truth_cwsi(capture: dict) -> float:
    """CWSI of the leaf surface the colour camera sees (true temperatures, each pixel weighted by its
    footprint on the ground, z^2), with the scene's true references."""
    truth = capture["ground_truth"]["canopy"]
    leaves = np.isin(capture["left_object_id"], [leaf["object_id"] for leaf in truth["leaves"]])
    weights = capture["left_depth"][leaves] ** 2
    mean_t = float(np.average(capture["left_temperature"][leaves], weights=weights))
    return (mean_t - truth["wet_ref_temp_c"]) / (truth["dry_ref_temp_c"] - truth["wet_ref_temp_c"])


def capture_for(seed: int, quick: bool = False) -> tuple[dict, np.ndarray]:
    rng = np.random.default_rng([seed, 15])
    options = SimThermalCameraOptions(seed=seed, **varied_thermal_mount(rng))
    direction = rng.normal(size=3)
    drift = thermal_from_colour_matrix(
        tuple(rng.uniform(-0.003, 0.003, 3)),
        tuple(0.4 * direction / np.linalg.norm(direction) * rng.uniform()),
    )
    width, height, fx = (640, 360, 500.0) if quick else (1280, 720, 1000.0)
    gantry = tuple(float(v) for v in rng.uniform(-40, 40, 2)) + (0.0,)
    capture = render_gantry_capture(
        seed,
        width=width,
        height=height,
        fx=fx,
        thermal=options,
        gantry_mm=gantry,
        scene_params={"varied": True},
    )
    return capture, drift


def measure_seed(seed: int, quick: bool = False) -> dict:
    capture, drift = capture_for(seed, quick)
    truth = capture["ground_truth"]["canopy"]
    row = {
        "pipeline": PIPELINE,
        "seed": seed,
        "metric": "canopy_cwsi",
        "value": None,
        "truth": visible_truth_cwsi(capture),
        "error": None,
        "goal": GOAL,
        "within_goal": False,
        "flagged": True,
        "reason": "",
        "truth_all_leaves": truth["canopy_cwsi"],
        "error_all_leaves": None,
        "within_goal_all_leaves": False,
        "mount_offset_m": float(np.linalg.norm(capture["thermal_from_left"][:3, 3])),
        "mount_rotation_deg": _mount_rotation_deg(capture["thermal_from_left"]),
        "canopy_height_m": _canopy_height_m(truth),
        "checks": {},
    }
    try:
        result = process_capture(
            capture["left"],
            capture["right"],
            capture["thermal"],
            # the calibration the host believes: the true mount, knocked by the drift
            FusionGeometry.from_calibrations(
                *calibration_records(capture, np.linalg.inv(drift) @ capture["thermal_from_left"])
            ),
            truth["air_temp_c"],
            ThermalConfig(),
        )
    except ReconstructionError as exc:  # a refusal with its reason is a flagged result
        row["reason"] = str(exc)
        return row
    summary = result.summary
    row["value"] = summary["canopy_cwsi"]
    row["error"] = summary["canopy_cwsi"] - row["truth"]
    row["within_goal"] = bool(abs(row["error"]) <= GOAL)
    row["error_all_leaves"] = summary["canopy_cwsi"] - truth["canopy_cwsi"]
    row["within_goal_all_leaves"] = bool(abs(row["error_all_leaves"]) <= GOAL)
    row["flagged"] = not summary["trustworthy"]
    row["reason"] = "; ".join(summary["reasons"])
    row["checks"] = {name: summary["quality"][name]["value"] for name in CHECK_FIGURES}
    return row


def _mount_rotation_deg(thermal_from_left: np.ndarray) -> float:
    """How far the thermal camera's axis is turned from the colour camera's (toe-in + bracket error)."""
    axis_z = np.asarray(thermal_from_left)[2, :3]  # the thermal z axis in the colour frame
    return float(np.degrees(np.arccos(np.clip(axis_z[2], -1.0, 1.0))))


def _canopy_height_m(truth: dict) -> float:
    """Highest leaf above the floor: canopies from 10 to 50 cm tall."""
    return float(max(plant["top_z_m"] for plant in truth["plants"]))


def run(seeds: list[int], quick: bool = False) -> list[dict]:
    """One row per seed (keys as every robustness bench's rows, plus the all-leaves truth, the mount
    and canopy of the seed and the self-check figures)."""
    return [measure_seed(seed, quick) for seed in seeds]


def _print_rows(rows: list[dict]) -> None:
    print(
        f"{'seed':>6} {'mount':>13} {'canopy':>6} {'cwsi':>7} {'visible':>7} {'error':>8} {'all lv':>8}"
        f" {'area':>5} {'shift':>7} {'mixed':>7}  ok  flagged  reason"
    )
    for r in rows:
        value = "-" if r["value"] is None else f"{r['value']:.4f}"
        error = "-" if r["error"] is None else f"{r['error']:+.4f}"
        error_all = "-" if r["error_all_leaves"] is None else f"{r['error_all_leaves']:+.4f}"
        c = r["checks"]
        figures = (
            f"{c['canopy_area_measured']:5.3f} {c['area_weighting_shift_cwsi']:+7.4f}"
            f" {c['mixed_pixel_shift_cwsi']:+7.4f}"
            if c
            else f"{'-':>5} {'-':>7} {'-':>7}"
        )
        print(
            f"{r['seed']:>6} {100 * r['mount_offset_m']:4.1f}cm {r['mount_rotation_deg']:4.1f}deg"
            f" {100 * r['canopy_height_m']:4.0f}cm {value:>7} {r['truth']:7.4f} {error:>8} {error_all:>8}"
            f" {figures}  {'y' if r['within_goal'] else 'N':>2}  {'yes' if r['flagged'] else 'no':>7}"
            f"  {r['reason'][:70]}"
        )


def _figures(rows: list[dict], error_key: str, within_key: str) -> dict:
    measured = [r for r in rows if r[error_key] is not None]
    errors = np.abs([r[error_key] for r in measured]) if measured else np.array([np.nan])
    return {
        "within_share": sum(r[within_key] for r in rows) / max(len(rows), 1),
        "median": float(np.median(errors)),
        "p90": float(np.percentile(errors, 90)),
        "max": float(np.max(errors)),
        "unflagged_failures": sum(1 for r in rows if not r[within_key] and not r["flagged"]),
        "false_alarms": sum(1 for r in rows if r[within_key] and r["flagged"]),
        "unflagged_seeds": [r["seed"] for r in rows if not r[within_key] and not r["flagged"]],
    }


def summarise(rows: list[dict], title: str) -> dict:
    """Print the per-seed table and the distributions (against the visible canopy, the truth, and
    against all leaves); return the figures against the visible canopy, with the all-leaves ones
    under ``all_leaves``."""
    print(f"\n{title}")
    _print_rows(rows)
    figures = _figures(rows, "error", "within_goal")
    figures["all_leaves"] = _figures(rows, "error_all_leaves", "within_goal_all_leaves")
    for label, f in (("visible canopy", figures), ("all leaves", figures["all_leaves"])):
        within = round(f["within_share"] * len(rows))
        print(
            f"  vs {label}: {within}/{len(rows)} within {GOAL} ({100 * f['within_share']:.0f} %);"
            f" |error| median {f['median']:.4f}, p90 {f['p90']:.4f}, max {f['max']:.4f};"
            f" {f['unflagged_failures']} unflagged failures {f['unflagged_seeds'] or ''};"
            f" {f['false_alarms']} good results flagged"
        )
    return figures


def _met(figures: dict) -> bool:
    return figures["within_share"] >= 0.95 and figures["unflagged_failures"] == 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_seed_arguments(parser, "640x360 colour, 2 tuning, 5 report and 5 fresh seeds")
    args = parser.parse_args(argv)
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.ERROR))
    tuning, report = chosen_seeds(args, TUNING_SEEDS, REPORT_SEEDS, 2, 5)
    fresh = chosen_fresh_seeds(args, TUNING_SEEDS, 5)
    print(f"thermal CWSI robustness: tuning seeds {tuning}; report seeds {report}; fresh seeds {fresh}")
    saved = {}
    if tuning:
        saved["tuning"] = run(tuning, args.quick)
        summarise(saved["tuning"], "tuning seeds")
    met = True
    for title, seeds in (("report seeds (2017 diagnosed)", report), ("fresh seeds (never tuned on)", fresh)):
        if not seeds:
            continue
        saved[title.split(" ")[0]] = rows = run(seeds, args.quick)
        save_rows(args, saved)
        figures = summarise(rows, title)
        for label, f in (("visible canopy", figures), ("all leaves", figures["all_leaves"])):
            print(
                f"acceptance on the {title.split(' (')[0]} vs {label} (>= 95 % within {GOAL},"
                f" zero unflagged failures): {'met' if _met(f) else 'MISSED'}"
            )
        met = met and _met(figures)
    save_rows(args, saved)
    return 0 if met else 1


if __name__ == "__main__":
    raise SystemExit(main())
