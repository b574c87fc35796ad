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
flagged (``trustworthy: false`` or refused with a reason). The truth is the scene's canopy CWSI (the
area mean over every leaf, hidden ones included); the table also shows the error against the canopy
the colour camera sees (``visible``), which is what a camera can measure.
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
from bench.robustness.seeds import add_seed_arguments, chosen_seeds  # noqa: E402
from host.thermal import FusionGeometry, ThermalConfig, process_capture  # noqa: E402

# 1000-1019 were the first report seeds; two unflagged failures there (a sandy soil taken for canopy)
# led to the floor-plane rule and the coverage checks, so they count as tuning seeds from then on
TUNING_SEEDS = list(range(100, 106)) + list(range(1000, 1020))
REPORT_SEEDS = list(range(2000, 2020))
GOAL = 0.015
PIPELINE = "thermal_cwsi"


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
        "truth": truth["canopy_cwsi"],
        "error": None,
        "goal": GOAL,
        "within_goal": False,
        "flagged": True,
        "reason": "",
        "visible_truth": visible_truth_cwsi(capture),
        "mount_offset_m": float(np.linalg.norm(capture["thermal_from_left"][:3, 3])),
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
    row["error"] = summary["canopy_cwsi"] - truth["canopy_cwsi"]
    row["within_goal"] = bool(abs(row["error"]) <= GOAL)
    row["flagged"] = not summary["trustworthy"]
    row["reason"] = "; ".join(summary["reasons"])
    return row


def run(seeds: list[int], quick: bool = False) -> list[dict]:
    return [measure_seed(seed, quick) for seed in seeds]


def summarise(rows: list[dict], title: str) -> dict:
    print(f"\n{title}")
    print(
        f"{'seed':>6} {'mount':>7} {'cwsi':>7} {'truth':>7} {'error':>8} {'visible':>8}  ok  flagged  reason"
    )
    for r in rows:
        value = "-" if r["value"] is None else f"{r['value']:.4f}"
        error = "-" if r["error"] is None else f"{r['error']:+.4f}"
        visible = "-" if r["value"] is None else f"{r['value'] - r['visible_truth']:+.4f}"
        print(
            f"{r['seed']:>6} {100 * r['mount_offset_m']:5.1f}cm {value:>7} {r['truth']:7.4f} {error:>8} {visible:>8}"
            f"  {'y' if r['within_goal'] else 'N':>2}  {'yes' if r['flagged'] else 'no':>7}  {r['reason'][:80]}"
        )
    measured = [r for r in rows if r["error"] is not None]
    errors = np.abs([r["error"] for r in measured]) if measured else np.array([np.nan])
    figures = {
        "within_share": sum(r["within_goal"] for r in rows) / max(len(rows), 1),
        "median": float(np.median(errors)),
        "p90": float(np.percentile(errors, 90)),
        "max": float(np.max(errors)),
        "unflagged_failures": sum(1 for r in rows if not r["within_goal"] and not r["flagged"]),
        "false_alarms": sum(1 for r in rows if r["within_goal"] and r["flagged"]),
    }
    print(
        f"  {sum(r['within_goal'] for r in rows)}/{len(rows)} within {GOAL} ({100 * figures['within_share']:.0f} %);"
        f" |error| median {figures['median']:.4f}, p90 {figures['p90']:.4f}, max {figures['max']:.4f};"
        f" {figures['unflagged_failures']} unflagged failures; {figures['false_alarms']} good results flagged"
    )
    return figures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_seed_arguments(parser, "640x360 colour, 2 tuning and 5 report seeds")
    args = parser.parse_args(argv)
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.ERROR))
    tuning, report = chosen_seeds(args, TUNING_SEEDS, REPORT_SEEDS, 2, 5)
    print(f"thermal CWSI robustness: tuning seeds {tuning}; report seeds {report}")
    if tuning:
        summarise(run(tuning, args.quick), "tuning seeds")
    figures = summarise(run(report, args.quick), "report seeds")
    met = figures["within_share"] >= 0.95 and figures["unflagged_failures"] == 0
    print(f"acceptance (>= 95 % within {GOAL}, zero unflagged failures): {'met' if met else 'MISSED'}")
    return 0 if met else 1


if __name__ == "__main__":
    raise SystemExit(main())
