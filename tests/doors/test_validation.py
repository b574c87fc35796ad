"""The helpers of agent.validation: quoting, nesting depth without parsing, limited JSON loading."""

from __future__ import annotations

import math

import pytest
from pydantic import BaseModel, TypeAdapter, ValidationError

from agent.validation import Finite, Int, json_depth, loads_limited, non_finite, quote


def test_quote_cuts_long_values_and_says_how_long():
    assert quote("abc") == "'abc'"
    long = quote("x" * 50_000_000)
    assert len(long) < 100 and long.endswith("(long)")
    assert quote(list(range(1000))).endswith("characters)") and len(quote(list(range(1000)))) < 100


def test_depth_ignores_brackets_inside_strings():
    assert json_depth(b'{"a": "[[[[[[", "b": [1, [2]]}') == 3
    assert json_depth(b'"\\"[[[["') == 0
    assert json_depth(b"[" * 40 + b"]" * 40) == 40


def test_loads_limited_refuses_before_parsing():
    assert loads_limited(b'{"a": [1, NaN]}')["a"][0] == 1  # NaN parses; the models refuse it
    with pytest.raises(ValueError, match="nested deeper"):
        loads_limited(b"[" * 60_000)
    with pytest.raises(ValueError, match="byte limit"):
        loads_limited(b" " * 70_000)
    with pytest.raises(ValueError, match="not valid JSON"):
        loads_limited(b"{")
    with pytest.raises(ValueError, match="UTF-8|not valid JSON"):
        loads_limited(b"\xff")


@pytest.mark.parametrize("value", [math.nan, math.inf, True, "1", 1e-320, -1e-320])
def test_finite_refuses(value):
    with pytest.raises(ValidationError):
        TypeAdapter(Finite(ge=-10, le=10)).validate_python(value)


@pytest.mark.parametrize("value", [True, 1.0, "1", math.nan])
def test_int_refuses(value):
    with pytest.raises(ValidationError):
        TypeAdapter(Int(ge=0)).validate_python(value)


def test_finite_accepts_ints_zero_and_normal_floats():
    adapter = TypeAdapter(Finite(ge=-10, le=10))
    assert [adapter.validate_python(v) for v in (0, 0.0, -3, 2.5e-300)] == [0, 0.0, -3, 2.5e-300]


def test_non_finite_finds_values_deep_inside():
    class M(BaseModel):
        a: list[dict[str, float]]

    assert non_finite(M(a=[{"x": 1.0}, {"y": math.inf}])) == [("a[1].y", "must be a finite number (got inf)")]
