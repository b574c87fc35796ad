"""JSON files in and out of the host, checked against the JSON Schemas in ``docs/schemas/``.

``load_json(path, kind)`` reads strictly (NaN/Infinity tokens and duplicate keys refused) and validates;
``validate(obj, kind, where)`` raises ``StorageError`` naming the file and the field, e.g.
``calib.json: stereo: left.K[2]: [0, 0] is too short``.
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

from agent.errors import StorageError

__all__ = ["SCHEMA_DIR", "schema", "validate", "load_json", "kinds"]

SCHEMA_DIR = Path(__file__).resolve().parents[2] / "docs" / "schemas"
MAX_JSON_BYTES = 64 * 1024 * 1024


def kinds() -> list[str]:
    return sorted(p.name.removesuffix(".schema.json") for p in SCHEMA_DIR.glob("*.schema.json"))


@cache
def schema(kind: str) -> dict:
    path = SCHEMA_DIR / f"{kind}.schema.json"
    if not path.is_file():
        raise StorageError(f"no schema {kind!r} in {SCHEMA_DIR} (have {kinds()})")
    return json.loads(path.read_text())


@cache
def _validator(kind: str):
    from jsonschema import Draft202012Validator
    from referencing import Registry, Resource

    resources = [(schema(k)["$id"], Resource.from_contents(schema(k))) for k in kinds()]
    resources += [(f"{k}.schema.json", Resource.from_contents(schema(k))) for k in kinds()]
    return Draft202012Validator(schema(kind), registry=Registry().with_resources(resources))


def _field(path) -> str:
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


def validate(obj: Any, kind: str, where: str) -> None:
    """Raise ``StorageError`` naming ``where`` and the first bad field when ``obj`` breaks the schema.

    The schemas live in the source tree (``docs/schemas/``); an installation without them (a wheel)
    says so once in the log and reads files with the pipelines' own checks only."""
    from jsonschema.exceptions import best_match

    if not SCHEMA_DIR.is_dir():
        _warn_missing_schemas()
        return

    error = best_match(_validator(kind).iter_errors(obj))
    if error is not None:
        message = " ".join(error.message.split())
        if len(message) > 200:
            message = message[:200] + "..."
        raise StorageError(
            f"{where}: {_field(error.absolute_path)}: {message} (schema docs/schemas/{kind}.schema.json)"
        )


@cache
def _warn_missing_schemas() -> None:
    import structlog

    structlog.get_logger().warning(
        "JSON schemas not installed: files checked by the pipelines only", folder=str(SCHEMA_DIR)
    )


def _refuse_constant(token: str):
    raise ValueError(f"{token} is not a JSON number (write a finite number)")


def _no_duplicates(pairs):
    out = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"key {key!r} appears twice")
        out[key] = value
    return out


def load_json(path: str | Path, kind: str | None = None) -> Any:
    """Read a JSON file strictly and (with ``kind``) validate it."""
    path = Path(path)
    try:
        if path.stat().st_size > MAX_JSON_BYTES:
            raise StorageError(f"{path}: {path.stat().st_size} bytes is too big for a JSON description")
        text = path.read_bytes().decode("utf-8")
        data = json.loads(text, parse_constant=_refuse_constant, object_pairs_hook=_no_duplicates)
    except FileNotFoundError:
        raise StorageError(f"{path}: no such file") from None
    except UnicodeDecodeError:
        raise StorageError(f"{path}: cannot read it as JSON: not a text (UTF-8) file") from None
    except RecursionError:
        raise StorageError(f"{path}: JSON nested too deeply") from None
    except ValueError as exc:  # JSONDecodeError is one
        raise StorageError(f"{path}: cannot read it as JSON: {exc}") from None
    except OSError as exc:
        raise StorageError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if kind is not None:
        validate(data, kind, str(path))
    return data
