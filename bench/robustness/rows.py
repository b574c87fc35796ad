"""One row of a robustness bench: a result against its truth, the goal, and whether the pipeline flagged it."""

from __future__ import annotations

from typing import Any


def result_row(
    pipeline: str,
    seed: int,
    metric: str,
    value: float | None,
    truth: float | None,
    goal: float,
    flagged: bool,
    reason: str,
    relative: bool = False,
    **extra: Any,
) -> dict[str, Any]:
    """The error is ``value - truth`` (or ``value / truth - 1`` when ``relative``); no value or no truth
    leaves it None, which is never within the goal."""
    error = None
    if value is not None and truth is not None:
        error = value / truth - 1.0 if relative else value - truth
    return {
        "pipeline": pipeline,
        "seed": seed,
        "metric": metric,
        "value": value,
        "truth": truth,
        "error": error,
        "goal": goal,
        "within_goal": bool(error is not None and abs(error) <= goal),
        "flagged": bool(flagged),
        "reason": reason,
        **extra,
    }
