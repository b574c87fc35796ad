"""The robustness benches' seed sets (``bench.robustness.seeds``): tuning, report and fresh seeds stay
apart, and an overlap is refused in one line."""

from __future__ import annotations

import argparse

import pytest

from bench.robustness.seeds import FRESH_SEEDS, add_seed_arguments, chosen_fresh_seeds, chosen_seeds


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_seed_arguments(parser, "quick")
    return parser.parse_args(list(argv))


def test_defaults_and_quick_take_the_first_few():
    tuning, report = chosen_seeds(_args(), [1, 2, 3], [10, 11, 12], 1, 2)
    assert (tuning, report) == ([1, 2, 3], [10, 11, 12])
    assert chosen_seeds(_args("--quick"), [1, 2, 3], [10, 11, 12], 1, 2) == ([1], [10, 11])
    assert chosen_fresh_seeds(_args(), [1, 2, 3], 5) == FRESH_SEEDS
    assert chosen_fresh_seeds(_args("--quick"), [1, 2, 3], 5) == FRESH_SEEDS[:5]
    assert chosen_fresh_seeds(_args("--fresh-seeds", "7", "8"), [1, 2, 3], 5) == [7, 8]


def test_fresh_seeds_were_never_tuning_or_report_seeds_of_either_bench():
    from bench.robustness import stems, thermal

    for bench in (stems, thermal):
        assert not set(FRESH_SEEDS) & (set(bench.TUNING_SEEDS) | set(bench.REPORT_SEEDS))


@pytest.mark.parametrize(
    "argv, message",
    [
        (("--tuning-seeds", "5", "--report-seeds", "5"), "tuning and report seeds must be disjoint"),
        (("--tuning-seeds", "3000"), "fresh seeds must not be tuning seeds"),
    ],
)
def test_an_overlap_is_refused_in_one_line(argv, message):
    args = _args(*argv)
    with pytest.raises(SystemExit, match=message):
        chosen_seeds(args, [1], [2], 1, 1)
        chosen_fresh_seeds(args, [1], 1)
