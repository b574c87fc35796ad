"""The tuning / report seed split every robustness bench uses: report figures come only from seeds that
were never used for tuning, and the two lists may not overlap."""

from __future__ import annotations

import argparse


def add_seed_arguments(parser: argparse.ArgumentParser, quick_help: str) -> None:
    parser.add_argument("--quick", action="store_true", help=quick_help)
    parser.add_argument("--report-seeds", type=int, nargs="*", default=None)
    parser.add_argument("--tuning-seeds", type=int, nargs="*", default=None)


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
