"""The tuning / report seed split every robustness bench uses: report figures come only from seeds that
were never used for tuning, and the lists may not overlap.

Three sets: ``tuning`` seeds (looked at while changing the code), ``report`` seeds (the set the last
figures were published on; once a failure there has been diagnosed they are no longer unseen, which
the bench says) and ``FRESH_SEEDS`` (first used for the issue-15 re-measure, never looked at before a
change was final).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

FRESH_SEEDS = list(range(3000, 3020))


def add_seed_arguments(parser: argparse.ArgumentParser, quick_help: str) -> None:
    parser.add_argument("--quick", action="store_true", help=quick_help)
    parser.add_argument("--report-seeds", type=int, nargs="*", default=None)
    parser.add_argument("--tuning-seeds", type=int, nargs="*", default=None)
    parser.add_argument(
        "--fresh-seeds", type=int, nargs="*", default=None, help=f"default {FRESH_SEEDS[0]}-{FRESH_SEEDS[-1]}"
    )
    parser.add_argument(
        "--rows-json", type=Path, default=None, help="also write every row (full reasons) to this JSON file"
    )


def save_rows(args: argparse.Namespace, rows_by_set: dict[str, list[dict]]) -> None:
    """Write the rows of each seed set to ``--rows-json`` (if given), so flags can be studied afterwards."""
    path = getattr(args, "rows_json", None)
    if path is not None:
        path.write_text(json.dumps(rows_by_set, indent=1, default=float))


def chosen_seeds(
    args: argparse.Namespace, tuning: list[int], report: list[int], quick_tuning: int, quick_report: int
) -> tuple[list[int], list[int]]:
    """The seeds asked for, else the defaults (their first few with ``--quick``); refuses an overlap."""
    chosen_tuning = (
        args.tuning_seeds if args.tuning_seeds is not None else tuning[: quick_tuning if args.quick else None]
    )
    chosen_report = (
        args.report_seeds if args.report_seeds is not None else report[: quick_report if args.quick else None]
    )
    if set(chosen_tuning) & set(chosen_report):
        raise SystemExit("error: tuning and report seeds must be disjoint")
    return chosen_tuning, chosen_report


def chosen_fresh_seeds(
    args: argparse.Namespace, tuning: list[int], quick_fresh: int, fresh: list[int] | None = None
) -> list[int]:
    """The fresh seeds asked for (``--fresh-seeds``), else ``FRESH_SEEDS`` (the first few with
    ``--quick``); refuses seeds that are also tuning seeds."""
    fresh = FRESH_SEEDS if fresh is None else fresh
    given = getattr(args, "fresh_seeds", None)
    chosen = given if given is not None else fresh[: quick_fresh if args.quick else None]
    chosen_tuning = args.tuning_seeds if args.tuning_seeds is not None else tuning
    if set(chosen) & set(chosen_tuning):
        raise SystemExit("error: fresh seeds must not be tuning seeds")
    return chosen
