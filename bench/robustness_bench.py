"""Robustness of every host pipeline on randomised simulated scenes the pipelines were not tuned on.

    python bench/robustness_bench.py [--only turntable,stems,thermal] [--seeds 3000-3019] [--quick]
    python bench/robustness_bench.py --only tuber          # the turntable's tuber part alone
    python bench/robustness_bench.py --only plant          # ... its plant part (rim, pose-less scale)
    python bench/robustness_bench.py --rows saved.jsonl    # the tables of rows printed before

Each pipeline is a module ``bench/robustness/<name>.py`` with ``run(seeds, quick) -> rows`` (one row
per seed and metric: pipeline, seed, metric, value, truth, error, goal, within_goal, flagged, reason)
and its own ``TUNING_SEEDS`` and ``REPORT_SEEDS`` (the split of bench/robustness/seeds.py); the bench
loads whichever modules exist, runs them on their report seeds (or ``--seeds``), refuses seeds that
overlap the tuning seeds, and prints per pipeline and metric: every seed's error, the distribution of
|error| (median / p90 / max), the share within the goal, and for each result outside its goal whether
it was flagged. Stems are grouped per pipeline (one row per stem; how many were found). The last line
counts the unflagged failures (the worst defect: a wrong number marked trustworthy); the exit code is 1
when there is any. Every row also goes to stderr as a JSON line (the turntable's as soon as measured,
the others' when their pipeline ends), which ``--rows`` reads back.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import sys
import time
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap, see host.sfm)
import numpy as np
import structlog

HERE = Path(__file__).resolve().parent
PIPELINES = ("turntable", "stems", "thermal")
PARTS = {"tuber": ("turntable", "tuber"), "plant": ("turntable", "plant")}  # --only tuber / plant
PARTS.update({"plant_posed": ("turntable", "plant_posed"), "plant_poseless": ("turntable", "plant_poseless")})


def _load(name: str):
    path = HERE / "robustness" / f"{name}.py"
    if not path.exists():
        return None
    spec = importlib.util.spec_from_file_location(f"robustness_{name}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # worker processes find the module's functions by this name
    spec.loader.exec_module(module)
    return module


def _seeds(text: str) -> list[int]:
    seeds: list[int] = []
    for part in text.split(","):
        first, _, last = part.partition("-")
        seeds += list(range(int(first), int(last) + 1)) if last else [int(first)]
    return seeds


def _ranges(seeds: list[int]) -> str:
    """1,2,3,7 -> "1-3,7"."""
    parts, ordered = [], sorted(seeds)
    for seed in ordered:
        if parts and seed == parts[-1][1] + 1:
            parts[-1][1] = seed
        else:
            parts.append([seed, seed])
    return ",".join(f"{a}-{b}" if b > a else f"{a}" for a, b in parts)


def _scaled(metric: str, value: float) -> str:
    """Errors in the unit a reader thinks in: mm for lengths, % for relative ones."""
    if value is None:
        return "-"
    if "_mm" in metric:  # rows already in millimetres (stems)
        return f"{value:+.2f}mm"
    if any(word in metric for word in ("volume", "scale")):
        return f"{value * 100:+.2f}%"
    if any(word in metric for word in ("axis", "height", "diameter", "width")):
        return f"{value * 1e3:+.2f}mm"
    return f"{value:+.4f}"


def _group(metric: str) -> str:
    """The table a row goes to: one per stem would be a table per stem ("diameter_mm stem3")."""
    return metric.split()[0] if metric.startswith(("diameter_mm", "spurious_stem", "pair")) else metric


def print_table(rows: list[dict]) -> int:
    """Per-seed errors, distribution and flags of one pipeline's rows; returns the unflagged failures."""
    unflagged = 0
    for metric in dict.fromkeys(_group(r["metric"]) for r in rows):
        mine = [r for r in rows if _group(r["metric"]) == metric]
        errors = np.array([abs(r["error"]) for r in mine if r["error"] is not None])
        within = sum(r["within_goal"] for r in mine)
        found = sum(r["value"] is not None for r in mine)
        failures = [r for r in mine if not r["within_goal"]]
        bad = [r for r in failures if not r["flagged"]]
        unflagged += len(bad)
        goal = _scaled(metric, mine[0]["goal"]).lstrip("+")
        dist = (
            f"median {_scaled(metric, float(np.median(errors))).lstrip('+')}  "
            f"p90 {_scaled(metric, float(np.percentile(errors, 90))).lstrip('+')}  "
            f"max {_scaled(metric, float(errors.max())).lstrip('+')}"
            if len(errors)
            else "no values"
        )
        measured = "" if found == len(mine) else f"  ({found}/{len(mine)} measured)"
        print(f"  {metric:<30} goal {goal:>7}  {within}/{len(mine)} within  |error| {dist}{measured}")
        per_seed = "  ".join(
            f"{r['seed']}:{_scaled(metric, r['error'])}{'' if r['within_goal'] else ('F' if r['flagged'] else '!')}"
            for r in mine
        )
        print(f"      {per_seed}")
        for r in failures:
            state = "flagged" if r["flagged"] else "NOT FLAGGED"
            print(
                f"      outside goal: seed {r['seed']} {_scaled(metric, r['error'])} {state}: {r['reason'][:160]}"
            )
    return unflagged


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--only",
        "--pipelines",
        dest="only",
        default=",".join(PIPELINES),
        help=f"comma-separated: {', '.join(PIPELINES)}, or a turntable part ({', '.join(PARTS)})",
    )
    parser.add_argument("--seeds", help="e.g. 2000-2019 or 1,2,3 (default: each pipeline's report seeds)")
    parser.add_argument("--quick", action="store_true", help="smaller runs, for a first look")
    parser.add_argument("--rows", type=Path, help="print the tables of rows saved before (JSON lines)")
    args = parser.parse_args()
    if args.rows:  # a bench stopped part-way leaves its rows on stderr: tables of what was measured
        rows = [
            json.loads(line[line.index("{") :])
            for line in args.rows.read_text().splitlines()
            if '"pipeline"' in line
        ]
        total = 0
        for name in dict.fromkeys(r["pipeline"] for r in rows):
            mine = [r for r in rows if r["pipeline"] == name]
            print(f"\n{name}: seeds {sorted({r['seed'] for r in mine})} (rows saved in {args.rows})")
            total += print_table(sorted(mine, key=lambda r: (r["metric"].split()[0], r["seed"])))
        print(f"\nunflagged failures: {total}")
        return 1 if total else 0
    logging.disable(logging.WARNING)
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.ERROR))
    total_unflagged, ran = 0, 0
    chosen = [name.strip() for name in args.only.split(",") if name.strip()]
    unknown = [name for name in chosen if name not in PIPELINES and name not in PARTS]
    if unknown:
        print(f"error: --only {','.join(unknown)}: not one of {', '.join((*PIPELINES, *PARTS))}")
        return 2
    runs: dict[str, tuple[str, ...] | None] = {}  # pipeline -> turntable parts (None: all)
    for name in chosen:
        pipeline, part = PARTS.get(name, (name, None))
        if part is None:
            runs[pipeline] = None
        elif pipeline not in runs or runs[pipeline] is not None:
            runs[pipeline] = (*(runs.get(pipeline) or ()), part)
    for name, parts in runs.items():
        module = _load(name)
        if module is None:
            print(f"{name}: no bench/robustness/{name}.py, skipped")
            continue
        try:
            seeds = _seeds(args.seeds) if args.seeds else list(module.REPORT_SEEDS)
        except ValueError:
            print(f"error: --seeds {args.seeds!r}: expected e.g. 3000-3019 or 1,2,3")
            return 2
        overlap = sorted(set(seeds) & set(module.TUNING_SEEDS))
        if overlap:
            print(f"{name}: seeds {overlap} were used for tuning; report on others")
            return 2
        start = time.perf_counter()
        rows = module.run(seeds, quick=args.quick, **({"parts": parts} if parts else {}))
        if name != "turntable":  # the turntable module prints its rows as it goes
            for row in rows:
                print(json.dumps(row, default=float), file=sys.stderr, flush=True)
        seconds = time.perf_counter() - start
        print(
            f"\n{name}: tuning seeds {_ranges(module.TUNING_SEEDS)} ({len(module.TUNING_SEEDS)}), "
            f"report seeds {_ranges(seeds)} ({len(seeds)}), "
            f"{'quick, ' if args.quick else ''}{seconds:.0f} s"
        )
        print("  (per seed: error; F = outside the goal and flagged, ! = outside the goal and NOT flagged)")
        total_unflagged += print_table(rows)
        ran += 1
    print(f"\n{ran} pipelines, unflagged failures: {total_unflagged}")
    return 1 if total_unflagged else 0


if __name__ == "__main__":
    raise SystemExit(main())
