"""One numeric policy for every door (TOML, CLI ``--param``, HTTP, Zenoh, driver options).

Numbers are finite (no NaN, no infinity, no 1e309), physical (no subnormal 1e-320 where a length or
an angle is meant), of the right type (no ``true`` for a number, no ``"1e3"`` for a number, no 2.5 for
a count) and inside ranges. The reusable annotated types below state that once; the models of
``agent.config``, ``agent.capture.plans`` and ``agent.commands`` are written with them, and driver
options are validated through ``validate_strict`` so a driver's own ``Options`` model gets the same
treatment. Every error names the field and quotes at most ``QUOTE_LIMIT`` characters of the value
(``quote``): a 50 MB bad value must not come back as a 50 MB error.

Incoming JSON (Zenoh payloads, HTTP bodies) is size- and depth-checked before it is parsed
(``loads_limited``), so a deeply nested document cannot reach Python's recursion limit.
"""

from __future__ import annotations

import json
import math
import re
import sys
from collections.abc import Sequence
from typing import Annotated, Any

import annotated_types
from pydantic import AfterValidator, BaseModel, Field, ValidationError

QUOTE_LIMIT = 80
MAX_JSON_BYTES = 64 * 1024  # every command fits in a few hundred bytes
MAX_JSON_DEPTH = 32


def quote(value: Any, limit: int = QUOTE_LIMIT) -> str:
    """``repr(value)`` cut to about ``limit`` characters, saying how long the whole was."""
    if isinstance(value, (str, bytes)) and len(value) > 4 * limit:
        value = value[: 2 * limit]  # do not repr 50 MB to show 80 characters of it
        total = "long"
    else:
        total = None
    text = repr(value)
    if len(text) <= limit and total is None:
        return text
    return f"{text[: limit - 1]}… ({total or f'{len(text)} characters'})"


def _physical(value: float) -> float:
    if value != 0.0 and abs(value) < sys.float_info.min:
        raise ValueError("not a physical number (subnormal float)")
    return value


def Finite(  # noqa: N802 - used like a type
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    description: str | None = None,
) -> Any:
    """A finite float, strict (int accepted, bool and str refused), optionally bounded."""
    return Annotated[
        float,
        Field(strict=True, allow_inf_nan=False, ge=ge, gt=gt, le=le, lt=lt, description=description),
        AfterValidator(_physical),
    ]


def Int(  # noqa: N802
    *, ge: int | None = None, le: int | None = None, description: str | None = None
) -> Any:
    """A strict int (bool, float and str refused), optionally bounded."""
    return Annotated[int, Field(strict=True, ge=ge, le=le, description=description)]


def Text(  # noqa: N802
    max_length: int, *, min_length: int = 0, pattern: str | None = None
) -> Any:
    """A strict, bounded string."""
    return Annotated[str, Field(strict=True, min_length=min_length, max_length=max_length, pattern=pattern)]


# -- error text ---------------------------------------------------------------------------------
def dotted(loc: tuple[Any, ...] | list[Any], prefix: str = "") -> str:
    """``("plans", "a", "cameras", 0)`` -> ``plans.a.cameras[0]`` (pydantic's internal tags dropped)."""
    out = prefix
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif isinstance(part, str) and (part.startswith("function-") or part in _TAGS):
            continue
        else:
            out += ("." if out else "") + str(part)
    return out


_TAGS = {"body", "float", "int", "str", "bool", "list", "tuple", "dict", "none", "constrained-float"}


def problems(
    exc: ValidationError | Sequence[Any],
    prefix: str = "",
    skip: set[str] | None = None,
    unknown: str = "unknown key",
) -> list[tuple[str, str]]:
    """``(field path, why)`` for each error (of a ``ValidationError`` or its ``errors()`` list, as
    FastAPI gives them), quoting at most ``QUOTE_LIMIT`` characters of the input."""
    out = []
    errors = exc.errors(include_url=False) if isinstance(exc, ValidationError) else exc
    for err in errors:
        loc = [p for p in err.get("loc", ()) if not (skip and p in skip)]
        path = dotted(loc, prefix)
        msg = err.get("msg", "invalid").removeprefix("Value error, ")
        if err.get("type") == "extra_forbidden":
            msg = unknown
        elif "input" in err and err.get("type") != "missing" and loc:  # not a whole-model check
            msg = f"{msg} (got {quote(err['input'])})"
        out.append((path, msg))
    return out


def describe(exc: ValidationError | Sequence[Any], prefix: str = "", unknown: str = "unknown key") -> str:
    """All problems on one line: ``a.b: why; c: why``."""
    found = problems(exc, prefix, unknown=unknown)
    return "; ".join(f"{path or 'arguments'}: {why}" for path, why in found)


def json_safe_errors(errors: Sequence[Any]) -> list[dict[str, Any]]:
    """Validation errors with inputs quoted (NaN and 60 KB values cannot go back into a JSON reply)."""
    out = []
    for err in errors:
        item = {"loc": [str(p) for p in err["loc"]], "type": err["type"], "msg": err["msg"]}
        if "input" in err:
            item["input"] = quote(err["input"])
        out.append(item)
    return out


# -- non-finite values anywhere ------------------------------------------------------------------
def non_finite(value: Any, path: str = "") -> list[tuple[str, str]]:
    """Paths of NaN/inf floats inside a validated value (a model, dict, list, tuple)."""
    if isinstance(value, float):
        if not math.isfinite(value):
            return [(path, f"must be a finite number (got {quote(value)})")]
        if value != 0.0 and abs(value) < sys.float_info.min:
            return [(path, f"not a physical number (got {quote(value)})")]
        return []
    if isinstance(value, BaseModel):
        items: Any = ((k, getattr(value, k)) for k in type(value).model_fields)
    elif isinstance(value, dict):
        items = value.items()
    elif isinstance(value, (list, tuple)):
        return [p for i, v in enumerate(value) for p in non_finite(v, f"{path}[{i}]")]
    else:
        return []
    return [p for k, v in items for p in non_finite(v, f"{path}.{k}" if path else str(k))]


def validate_strict(model: type[BaseModel], data: dict[str, Any], prefix: str = "") -> BaseModel:
    """Validate plain data (TOML) with JSON-strict semantics: no bool for a number, no str for a
    number, no float for an int; strings are still accepted for paths, enums and tuples from arrays.
    Then refuse any non-finite float the model let through. Raises ``ValueError`` with problems."""
    text = json.dumps(data, default=str)  # TOML dates become strings; NaN stays NaN
    try:
        result = model.model_validate_json(text, strict=True)
    except ValidationError as exc:
        raise InvalidInput(problems(exc, prefix)) from None
    bad = non_finite(result, prefix)
    if bad:
        raise InvalidInput(bad)
    return result


class InvalidInput(ValueError):
    """Problems found by the helpers above: a list of ``(path, why)``."""

    def __init__(self, found: list[tuple[str, str]]):
        self.problems = found
        super().__init__("; ".join(f"{p or 'value'}: {w}" for p, w in found))


# -- ranges a device states for itself ------------------------------------------------------------
def field_bounds(model: type[BaseModel], name: str) -> tuple[float | None, float | None]:
    """The (lowest, highest) a model's field accepts, from its ge/gt/le/lt constraints."""
    field = model.model_fields.get(name)
    low = high = None
    for meta in field.metadata if field is not None else ():
        if isinstance(meta, (annotated_types.Ge, annotated_types.Gt)):
            low = float(getattr(meta, "ge", getattr(meta, "gt", None)))
        elif isinstance(meta, (annotated_types.Le, annotated_types.Lt)):
            high = float(getattr(meta, "le", getattr(meta, "lt", None)))
    return low, high


def outside_bounds(model: type[BaseModel], values: dict[str, Any]) -> list[tuple[str, str]]:
    """Values outside the range the device's own ``Options`` model declares for the same field."""
    out = []
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        low, high = field_bounds(model, name)
        if (low is not None and value < low) or (high is not None and value > high):
            span = f"{'-inf' if low is None else f'{low:g}'}..{'inf' if high is None else f'{high:g}'}"
            out.append((name, f"{value:g} is outside this device's range {span}"))
    return out


# -- JSON from the network -------------------------------------------------------------------------
_STRINGS = re.compile(rb'"(?:[^"\\]|\\.)*"', re.DOTALL)


def json_depth(data: bytes) -> int:
    """Deepest nesting of arrays/objects in a JSON text, without parsing it."""
    depth = deepest = 0
    for ch in _STRINGS.sub(b'""', data):
        if ch in (0x5B, 0x7B):  # [ {
            depth += 1
            deepest = max(deepest, depth)
        elif ch in (0x5D, 0x7D):
            depth -= 1
    return deepest


def loads_limited(data: bytes, max_bytes: int = MAX_JSON_BYTES, max_depth: int = MAX_JSON_DEPTH) -> Any:
    """Parse a JSON payload from the network: size and depth are checked before parsing. NaN and
    Infinity literals parse (Python's json writes them) and are refused by the models, naming the
    field. Raises ``ValueError`` with one line."""
    if len(data) > max_bytes:
        raise ValueError(f"payload of {len(data)} bytes is over the {max_bytes}-byte limit")
    if json_depth(data) > max_depth:
        raise ValueError(f"payload nested deeper than {max_depth} levels")
    try:
        return json.loads(data)
    except UnicodeDecodeError:
        raise ValueError("payload is not UTF-8") from None
    except RecursionError:  # cannot happen below the depth limit; never let it escape anyway
        raise ValueError("payload nested too deeply") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"payload is not valid JSON ({exc.msg} at character {exc.pos})") from None
