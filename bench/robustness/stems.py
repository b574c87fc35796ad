"""Stem diameters on randomised stems scenes: per-stem error against the truth, and whether each
result outside the goal was flagged.

    python bench/robustness/stems.py                 # tuning seeds, then the report seeds
    python bench/robustness/stems.py --quick         # 2/3 resolution, fewer seeds

Each seed renders the ``stems`` scene with ``varied=True`` (any bark colour green/olive/brown/reddish/
grey, any soil, 3-7 stems of 6-40 mm leaning up to 12 degrees anywhere across the view) as a rectified
stereo pair (38 mm baseline), runs SGBM (``host.stereo``) and ``host.stems.measure_stems_in_cloud``
(geometry first), and matches each true stem to a measured one. Goal per stem: |error| <= 3 mm, or the
stem flagged (``trustworthy: false`` or a failed stem); overall: >= 90 % found, MAE <= 1.0 mm.
``run(seeds, quick=False) -> rows`` (one row per true stem, and per spurious stem or crashed pair, each
with the seed's bark colour) and ``summarise(rows, title) -> figures`` (also per bark colour) are what
``bench/robustness_bench.py`` calls. Report seeds 2000-2019 as published; ``FRESH_SEEDS`` 3000-3019
(``bench.robustness.seeds``) first run for the issue-15 re-measure.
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
from bench.robustness.rows import result_row  # noqa: E402
from bench.robustness.seeds import (  # noqa: E402
    add_seed_arguments,
    chosen_fresh_seeds,
    chosen_seeds,
    save_rows,
)
from bench.robustness.stem_flags import print_flag_study  # noqa: E402
from host.stems import (  # noqa: E402
    axis_distance_m,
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


def _row(seed, metric, value, truth, goal, flagged, reason, bark=None) -> dict:
    return result_row(PIPELINE, seed, metric, value, truth, goal, flagged, reason, bark=bark)


def measure_seed(seed: int, quick: bool = False) -> list[dict]:
    size, focal = ((853, 480), 667.0) if quick else (None, None)
    pair = render_stems_pair(seed, size=size, focal_px=focal, scene_params={"varied": True})
    truth = pair["truth"]["stems"]
    rows = _measure_pair(seed, pair, truth)
    for row in rows:
        row["bark"] = pair["truth"].get("look", {}).get("bark")
    return rows


def _measure_pair(seed: int, pair: dict, truth: list[dict]) -> list[dict]:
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
    w2c = np.asarray(pair["world_to_cam"])
    fit_matches = match_to_truth(
        [f.centre_m for f in scan.fits], truth, w2c, radii_m=[f.diameter_m / 2 for f in scan.fits]
    )
    rows, used = [], set()
    for stem in truth:
        name, true_mm = stem["name"], 1000 * stem["diameter_m"]
        fits = [f for f, m in zip(scan.fits, fit_matches, strict=True) if m is not None and m["name"] == name]
        if fits:
            fit = min(fits, key=lambda f: f.trustworthy)  # two fits on one stem: the doubtful one counts
            used.update(id(f) for f in fits)
            row = _row(
                seed,
                f"diameter_mm {name}",
                1000 * fit.diameter_m,
                true_mm,
                GOAL_MM,
                not fit.trustworthy,
                "; ".join(fit.reasons),
            )
            failed = [name for name, check in fit.quality.items() if not check["passed"]]
            rows.append({**row, "checks": _check_figures(fit), "failed": failed})
            continue
        failed = [f for f in scan.failures if _inside_failure(f, stem, w2c)]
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


def _inside_failure(failure: dict, stem: dict, world_to_cam: np.ndarray) -> bool:
    """A true stem is inside a failed column when its axis passes within the column's half width
    (``width_m``) plus 1 cm of the column's centre, or within 3 cm: two stems side by side that
    formed one column are both unmeasured, and both are flagged by its failure."""
    reach = max(0.03, failure.get("width_m", 0.0) / 2 + 0.01)
    return axis_distance_m(failure["centre_m"], stem, world_to_cam) < reach


def _check_figures(fit) -> dict:
    """Every self-check's figure of a fitted stem, passed or not, so what a flag reads on good and on
    wrong stems can be compared (``--rows-json``)."""
    figures = {name: check["value"] for name, check in fit.quality.items()}
    figures["diameter_fit_mm"] = 1000 * fit.diameter_fit_m
    figures["diameter_silhouette_mm"] = 1000 * fit.diameter_silhouette_m
    figures["diameter_sigma_mm"] = 1000 * fit.diameter_sigma_m
    return figures


def run(seeds: list[int], quick: bool = False) -> list[dict]:
    rows = []
    for seed in seeds:
        rows += measure_seed(seed, quick)
    return rows


def _figures(rows: list[dict]) -> dict:
    stems = [r for r in rows if r["metric"].startswith("diameter_mm")]
    found = [r for r in stems if r["value"] is not None]
    errors = np.abs([r["error"] for r in found]) if found else np.array([np.nan])
    return {
        "stems": len(stems),
        "found_share": len(found) / max(len(stems), 1),
        "mae_mm": float(np.mean(errors)),
        "median_mm": float(np.median(errors)),
        "p90_mm": float(np.percentile(errors, 90)),
        "max_mm": float(np.max(errors)),
        "out_of_goal": sum(1 for r in rows if not r["within_goal"]),
        "unflagged_failures": sum(1 for r in rows if not r["within_goal"] and not r["flagged"]),
        "crashes": sum(1 for r in rows if r["reason"].startswith("crash")),
        "flagged_within_goal": sum(1 for r in rows if r["within_goal"] and r["flagged"]),
    }


def summarise(rows: list[dict], title: str) -> dict:
    """Print the per-seed table, the distribution and one line per bark colour; return the acceptance
    figures (per bark colour under ``by_bark``)."""
    print(f"\n{title}")
    print(f"{'seed':>6} {'bark':>8} {'stem':>16} {'value':>8} {'truth':>7} {'error':>7}  ok  flagged  reason")
    for r in rows:
        value = "-" if r["value"] is None else f"{r['value']:.2f}"
        truth = "-" if r["truth"] is None else f"{r['truth']:.2f}"
        error = "-" if r["error"] is None else f"{r['error']:+.2f}"
        print(
            f"{r['seed']:>6} {r.get('bark') or '-':>8} {r['metric'].removeprefix('diameter_mm '):>16} {value:>8}"
            f" {truth:>7} {error:>7}  {'y' if r['within_goal'] else 'N':>2}  {'yes' if r['flagged'] else 'no':>7}"
            f"  {r['reason'][:70]}"
        )
    figures = _figures(rows)
    print(
        f"  {round(figures['found_share'] * figures['stems'])}/{figures['stems']} stems found"
        f" ({100 * figures['found_share']:.0f} %), |error| MAE"
        f" {figures['mae_mm']:.3f} mm, median {figures['median_mm']:.3f}, p90 {figures['p90_mm']:.3f},"
        f" max {figures['max_mm']:.3f} mm; {figures['out_of_goal']} outside the goal, of them"
        f" {figures['unflagged_failures']} unflagged; {figures['crashes']} crashes;"
        f" {figures['flagged_within_goal']} good results flagged (false alarms)"
    )
    figures["by_bark"] = {}
    for bark in sorted({r.get("bark") for r in rows if r.get("bark")}):
        f = _figures([r for r in rows if r.get("bark") == bark])
        figures["by_bark"][bark] = f
        print(
            f"  bark {bark:>8}: {round(f['found_share'] * f['stems'])}/{f['stems']} found,"
            f" MAE {f['mae_mm']:.3f} mm, max {f['max_mm']:.3f} mm, {f['unflagged_failures']} unflagged,"
            f" {f['crashes']} crashes"
        )
    return figures


def _met(figures: dict) -> bool:
    return (
        figures["found_share"] >= 0.9
        and figures["mae_mm"] <= 1.0
        and figures["crashes"] == 0
        and figures["unflagged_failures"] == 0
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_seed_arguments(parser, "2/3 resolution, 3 tuning, 5 report and 5 fresh seeds")
    parser.add_argument(
        "--flag-study",
        action="store_true",
        help="also print what each self-check reads on good and wrong stems, pooled over every set run",
    )
    args = parser.parse_args(argv)
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.ERROR))
    tuning, report = chosen_seeds(args, TUNING_SEEDS, REPORT_SEEDS, 3, 5)
    fresh = chosen_fresh_seeds(args, TUNING_SEEDS, 5)
    print(f"stems robustness: tuning seeds {tuning}; report seeds {report}; fresh seeds {fresh}")
    saved = {}
    if tuning:
        saved["tuning"] = run(tuning, args.quick)
        summarise(saved["tuning"], "tuning seeds")
    met = True
    for title, seeds in (("report seeds", report), ("fresh seeds (never tuned on)", fresh)):
        if not seeds:
            continue
        saved[title.split(" ")[0]] = rows = run(seeds, args.quick)
        save_rows(args, saved)
        ok = _met(summarise(rows, title))
        print(
            f"acceptance on the {title.split(' (')[0]} (>= 90 % found, MAE <= 1.0 mm, no crash,"
            f" zero unflagged): {'met' if ok else 'MISSED'}"
        )
        met = met and ok
    save_rows(args, saved)
    if args.flag_study:
        print_flag_study([r for rows in saved.values() for r in rows], " + ".join(saved))
    return 0 if met else 1


if __name__ == "__main__":
    raise SystemExit(main())
