"""Frame metadata as JSON on the bus (a frame's attachment): written by the agent, read by the host.

orjson where it can, the standard library where it cannot. On a frame's metadata (about 1 kB, 40
keys, bench/frame_profile.py) orjson writes in ~1.6 µs and reads in ~3.5 µs; ``json`` takes ~14 and
~13 µs, the largest share of a frame's own Python work on each side after the checksum.

The text means what ``json.dumps(meta, separators=(",", ":"), default=str)`` meant before, value for
value: numbers stay numbers (a NumPy float, a float subclass, is written as a float, as ``json`` does),
anything else JSON has no type for (NumPy integers, datetimes, dataclasses, paths) becomes its
``str``. Three differences, all valid JSON: non-ASCII text is UTF-8 rather than ``\\uXXXX`` escapes, a
NaN or infinity is ``null`` (``json`` wrote ``NaN``, which is not JSON), and a plain ``Enum`` is its
value. What orjson refuses (integers past 64 bits, non-string keys) is written by ``json``.

Reading is ``json.loads`` exactly: what orjson refuses (``NaN`` from older agents, integers past 64
bits) is read again by ``json``, so no frame an older host took is refused now, and what neither reads
raises ``ValueError`` as before.
"""

from __future__ import annotations

import json
from typing import Any

try:
    import orjson
except ImportError:  # pragma: no cover - orjson is a dependency; a board without its wheel still works
    orjson = None

_JSON = json.JSONEncoder(separators=(",", ":"), default=str)
# dataclasses and datetimes to ``default`` (``str``), as ``json`` writes them
_OPTIONS = 0 if orjson is None else orjson.OPT_PASSTHROUGH_DATACLASS | orjson.OPT_PASSTHROUGH_DATETIME


def _default(value: Any) -> Any:
    if isinstance(value, float):  # a float subclass (numpy.float64): a number, as json writes it
        return float(value)
    return str(value)


def dumps(meta: dict[str, Any]) -> bytes:
    """The metadata as compact UTF-8 JSON."""
    if orjson is not None:
        try:
            return orjson.dumps(meta, default=_default, option=_OPTIONS)
        except TypeError:  # orjson.JSONEncodeError: a big integer, a non-string key, deep nesting
            pass
    return _JSON.encode(meta).encode()


def loads(data: bytes | bytearray | memoryview | str) -> Any:
    """Parse metadata JSON; ``ValueError`` when it is not JSON."""
    if orjson is not None:
        try:
            return orjson.loads(data)
        except ValueError:  # orjson.JSONDecodeError: NaN, a big integer, or not JSON at all
            pass
    return json.loads(bytes(data) if isinstance(data, memoryview) else data)
