"""Stem diameters on randomised stems scenes: per-stem error against the truth, and whether each
result outside the goal was flagged.

    python bench/robustness/stems.py                 # tuning seeds, then the report seeds
    python bench/robustness/stems.py --quick         # 2/3 resolution, fewer seeds

Each seed renders the ``stems`` scene with ``varied=True`` (any bark colour green/olive/brown/reddish/
grey, any soil, 3-7 stems of 6-40 mm leaning up to 12 degrees anywhere across the view) as a rectified
stereo pair (38 mm baseline), runs SGBM (``host.stereo``) and ``host.stems.measure_stems_in_cloud``
(geometry first), and matches each true stem to a measured one. Goal per stem: |error| <= 3 mm, or the
stem flagged (``trustworthy: false`` or a failed stem); overall: >= 90 % found, MAE <= 1.0 mm.
``run`` returns one row per true stem (and per spurious stem or crashed pair).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np
import structlog

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from agent.errors import ReconstructionError  # noqa: E402
from bench.robustness.seeds import add_seed_arguments, chosen_seeds  # noqa: E402
from host.stems import (  # noqa: E402
    match_to_truth,
    measure_stems_in_cloud,
    render_stems_pair,
    stereo_of_pair,
)

# 1000-1019 were the first report seeds; a thin stem read 3.3 mm wide unflagged there led to the
# relative limit of the circle-silhouette check, so they count as tuning seeds from then on
TUNING_SEEDS = list(range(100, 110)) + list(range(1000, 1020))
REPORT_SEEDS = list(range(2000, 2020))
GOAL_MM = 3.0  # per stem: beyond this a diameter must be flagged
PIPELINE = "stems"


def _row(seed, metric, value, truth, goal, flagged, reason) -> dict:
    error = None if value is None or truth is None else value - truth
    within = error is not None and abs(error) <= goal
    return {
        "pipeline": PIPELINE,
        "seed": seed,
        "metric": metric,
        "value": value,
        "truth": truth,
        "error": error,
        "goal": goal,
        "within_goal": bool(within),
        "flagged": bool(flagged),
        "reason": reason,
    }


def measure_seed(seed: int, quick: bool = False) -> list[dict]:
    size, focal = ((853, 480), 667.0) if quick else (None, None)
    pair = render_stems_pair(seed, size=size, focal_px=focal, scene_params={"varied": True})
    truth = pair["truth"]["stems"]
    try:
        stereo = stereo_of_pair(pair)
        scan = measure_stems_in_cloud(stereo.points, stereo.colors)
    except ReconstructionError as exc:  # a refusal with its reason: every stem of the pair is flagged
        return [
            _row(seed, f"diameter_mm {s['name']}", None, 1000 * s["diameter_m"], GOAL_MM, True, str(exc))
            for s in truth
        ]
    except Exception as exc:  # noqa: BLE001 - a crash is what this bench exists to catch
        return [_row(seed, "pair", None, None, GOAL_MM, False, f"crash: {type(exc).__name__}: {exc}")]
    w2c = pair["world_to_cam"]
    fit_matches = match_to_truth([f.centre_m for f in scan.fits], truth, w2c)
    failure_matches = match_to_truth([f["centre_m"] for f in scan.failures], truth, w2c, 0.03)
    rows, used = [], set()
    for stem in truth:
        name, true_mm = stem["name"], 1000 * stem["diameter_m"]
        fits = [f for f, m in zip(scan.fits, fit_matches, strict=True) if m is not None and m["name"] == name]
        if fits:
            fit = min(fits, key=lambda f: f.trustworthy)  # two fits on one stem: the doubtful one counts
            used.update(id(f) for f in fits)
            rows.append(
                _row(
                    seed,
                    f"diameter_mm {name}",
                    1000 * fit.diameter_m,
                    true_mm,
                    GOAL_MM,
                    not fit.trustworthy,
                    "; ".join(fit.reasons),
                )
            )
            continue
        failed = [f for f, m in zip(scan.failures, failure_matches, strict=True) if m and m["name"] == name]
        reason = failed[0]["reason"] if failed else "not found"
        rows.append(_row(seed, f"diameter_mm {name}", None, true_mm, GOAL_MM, bool(failed), reason))
    for fit in scan.fits:
        if id(fit) not in used:  # a stem where there is none: fine only if it says it is doubtful
            rows.append(
                _row(
                    seed,
                    "spurious_stem",
                    1000 * fit.diameter_m,
                    None,
                    GOAL_MM,
                    not fit.trustworthy,
                    "; ".join(fit.reasons),
                )
            )
    return rows


def run(seeds: list[int], quick: bool = False) -> list[dict]:
    rows = []
    for seed in seeds:
        rows += measure_seed(seed, quick)
    return rows


def summarise(rows: list[dict], title: str) -> dict:
    """Print the per-seed table and the distribution; return the acceptance figures."""
    print(f"\n{title}")
    print(f"{'seed':>6} {'stem':>16} {'value':>8} {'truth':>7} {'error':>7}  ok  flagged  reason")
    for r in rows:
        value = "-" if r["value"] is None else f"{r['value']:.2f}"
        truth = "-" if r["truth"] is None else f"{r['truth']:.2f}"
        error = "-" if r["error"] is None else f"{r['error']:+.2f}"
        print(
            f"{r['seed']:>6} {r['metric'].removeprefix('diameter_mm '):>16} {value:>8} {truth:>7} {error:>7}"
            f"  {'y' if r['within_goal'] else 'N':>2}  {'yes' if r['flagged'] else 'no':>7}  {r['reason'][:70]}"
        )
    stems = [r for r in rows if r["metric"].startswith("diameter_mm")]
    found = [r for r in stems if r["value"] is not None]
    errors = np.abs([r["error"] for r in found]) if found else np.array([np.nan])
    unflagged = [r for r in rows if not r["within_goal"] and not r["flagged"]]
    crashes = [r for r in rows if r["reason"].startswith("crash")]
    figures = {
        "stems": len(stems),
        "found_share": len(found) / max(len(stems), 1),
        "mae_mm": float(np.mean(errors)),
        "median_mm": float(np.median(errors)),
        "p90_mm": float(np.percentile(errors, 90)),
        "max_mm": float(np.max(errors)),
        "out_of_goal": sum(1 for r in rows if not r["within_goal"]),
        "unflagged_failures": len(unflagged),
        "crashes": len(crashes),
        "flagged_within_goal": sum(1 for r in rows if r["within_goal"] and r["flagged"]),
    }
    print(
        f"  {len(found)}/{len(stems)} stems found ({100 * figures['found_share']:.0f} %), |error| MAE"
        f" {figures['mae_mm']:.3f} mm, median {figures['median_mm']:.3f}, p90 {figures['p90_mm']:.3f},"
        f" max {figures['max_mm']:.3f} mm; {figures['out_of_goal']} outside the goal, of them"
        f" {figures['unflagged_failures']} unflagged; {figures['crashes']} crashes;"
        f" {figures['flagged_within_goal']} good results flagged (false alarms)"
    )
    return figures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_seed_arguments(parser, "2/3 resolution, 3 tuning and 5 report seeds")
    args = parser.parse_args(argv)
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.ERROR))
    tuning, report = chosen_seeds(args, TUNING_SEEDS, REPORT_SEEDS, 3, 5)
    print(f"stems robustness: tuning seeds {tuning}; report seeds {report}")
    if tuning:
        summarise(run(tuning, args.quick), "tuning seeds")
    figures = summarise(run(report, args.quick), "report seeds")
    met = (
        figures["found_share"] >= 0.9
        and figures["mae_mm"] <= 1.0
        and figures["crashes"] == 0
        and figures["unflagged_failures"] == 0
    )
    print(
        f"acceptance (>= 90 % found, MAE <= 1.0 mm, no crash, zero unflagged): {'met' if met else 'MISSED'}"
    )
    return 0 if met else 1


if __name__ == "__main__":
    raise SystemExit(main())
