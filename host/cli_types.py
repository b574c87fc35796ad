"""argparse type functions: numbers are refused where they enter (NaN, inf, out of range, not a number).

Each returns a callable for ``add_argument(type=...)``; argparse turns its ``ArgumentTypeError`` into
``python -m host X: error: argument --name: <why>`` and exit code 2.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path

__all__ = ["finite_float", "bounded_int", "existing_file", "existing_dir", "float_list"]


def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def _check_range(value: float, low: float | None, high: float | None, low_open: bool, unit: str) -> None:
    suffix = f" {unit}" if unit else ""
    if low is not None and (value < low or (low_open and value == low)):
        relation = ">" if low_open else ">="
        raise argparse.ArgumentTypeError(f"{value:g}{suffix} is out of range: must be {relation} {low:g}")
    if high is not None and value > high:
        raise argparse.ArgumentTypeError(f"{value:g}{suffix} is out of range: must be <= {high:g}")


def finite_float(
    low: float | None = None, high: float | None = None, *, low_open: bool = False, unit: str = ""
) -> Callable[[str], float]:
    """A finite float within [low, high] (``low_open``: strictly above ``low``)."""

    def parse(text: str) -> float:
        value = _number(text)
        _check_range(value, low, high, low_open, unit)
        return value

    parse.__name__ = "number"  # argparse names the type in its messages
    return parse


def bounded_int(low: int | None = None, high: int | None = None) -> Callable[[str], int]:
    """An integer written as one (no ``1.5``, no ``1e3``) within [low, high]."""

    def parse(text: str) -> int:
        try:
            value = int(text.strip(), 10)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        _check_range(value, low, high, False, "")
        return value

    parse.__name__ = "integer"
    return parse


def float_list(
    count: int, low: float | None = None, high: float | None = None, *, low_open: bool = False
) -> Callable[[str], list[float]]:
    """``count`` comma-separated finite floats, each within [low, high]."""

    def parse(text: str) -> list[float]:
        parts = [p for p in text.split(",")]
        if len(parts) != count:
            raise argparse.ArgumentTypeError(f"{text!r}: want {count} comma-separated numbers")
        values = [_number(p.strip()) for p in parts]
        for value in values:
            _check_range(value, low, high, low_open, "")
        return values

    parse.__name__ = "numbers"
    return parse


def existing_file(text: str) -> Path:
    path = Path(text)
    if not path.exists():
        raise argparse.ArgumentTypeError(f"{text}: no such file")
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{text}: not a file")
    if path.stat().st_size == 0:
        raise argparse.ArgumentTypeError(f"{text}: the file is empty")
    return path


existing_file.__name__ = "file"


def existing_dir(text: str) -> Path:
    path = Path(text)
    if not path.exists():
        raise argparse.ArgumentTypeError(f"{text}: no such folder")
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: not a folder")
    return path


existing_dir.__name__ = "folder"
