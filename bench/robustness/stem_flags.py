"""What each stem self-check reads on good and on wrong stems: the evidence for (or against) moving its
limit.

A check that fires on good stems is a false alarm; one that fires alone on a wrong stem (|error| over
the goal) is the only thing between that stem and an unflagged miss. A limit may be tightened only where
the figure separates the two with margin: every wrong stem a check alone catches must stay outside the
new limit. ``flag_study(rows)`` pools the rows of ``bench/robustness/stems.py`` (any seed sets, fitted
stems only: each row carries ``checks`` (every figure) and ``failed`` (the checks that fired)) and
``print_flag_study`` prints one block per check.

    python bench/robustness/stems.py --fresh-seeds 3000 3001 --flag-study
"""

from __future__ import annotations

import numpy as np


def _fitted(rows: list[dict]) -> list[dict]:
    return [r for r in rows if r.get("checks") and r.get("failed") is not None and r["truth"] is not None]


def flag_study(rows: list[dict]) -> dict[str, dict]:
    """Per check: how often it fires on good / wrong stems, alone or not, and its figure on each."""
    fitted = _fitted(rows)
    names = sorted({name for r in fitted for name in r["failed"]})
    study = {}
    for name in names:
        good = [r for r in fitted if r["within_goal"]]
        wrong = [r for r in fitted if not r["within_goal"]]
        study[name] = {
            "fires_good": sum(name in r["failed"] for r in good),
            "fires_wrong": sum(name in r["failed"] for r in wrong),
            "alone_good": sum(r["failed"] == [name] for r in good),
            "alone_wrong": [
                (r["seed"], r["metric"], r["error"], r["checks"][name])
                for r in wrong
                if r["failed"] == [name]
            ],
            "good_flagged_figures": sorted(r["checks"][name] for r in good if name in r["failed"]),
            "good_passed_figures": [r["checks"][name] for r in good if name not in r["failed"]],
            "wrong_figures": [(r["seed"], r["metric"], r["error"], r["checks"][name]) for r in wrong],
        }
    return study


def _spread(values: list[float]) -> str:
    if not values:
        return "-"
    low, median, high = np.percentile(values, [0, 50, 100])
    return f"{low:.3g} .. {high:.3g} (median {median:.3g}, n {len(values)})"


def print_flag_study(rows: list[dict], title: str) -> dict[str, dict]:
    """One block per check that fired: counts, then its figure on good and on wrong stems."""
    fitted = _fitted(rows)
    good = sum(r["within_goal"] for r in fitted)
    print(
        f"\nflag study: {title} ({len(fitted)} fitted stems, {good} within the goal, {len(fitted) - good} outside)"
    )
    study = flag_study(rows)
    for name, s in study.items():
        print(
            f"  {name}: fires on {s['fires_good']} good ({s['alone_good']} alone) and {s['fires_wrong']} wrong"
            f" ({len(s['alone_wrong'])} alone: without it they would be unflagged)"
        )
        print(f"    good, flagged: {_spread(s['good_flagged_figures'])}")
        print(f"    good, passed:  {_spread(s['good_passed_figures'])}")
        for seed, metric, error, figure in s["wrong_figures"]:
            alone = " (alone)" if (seed, metric, error, figure) in s["alone_wrong"] else ""
            print(
                f"    wrong: seed {seed} {metric.removeprefix('diameter_mm ')} error {error:+.2f} mm reads {figure:.4g}{alone}"
            )
    return study
