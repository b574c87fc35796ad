"""The frame path's faster pieces give what the slower ones gave: the CRC-32C package codec picks
agrees with the other one (and with the protocol page's pure-Python code) on every length, offset
and buffer kind; the metadata JSON reads back as the standard library's did, value for value, and
reads everything the standard library read (older agents' ``NaN``, big integers)."""

from __future__ import annotations

import dataclasses
import datetime
import json
from pathlib import Path

import numpy as np
import pytest

from agent import codec, meta_json


def _crc32c_pure(data: bytes) -> int:
    """The protocol page's table CRC-32C (docs/protocol.md#checksum), written out again here."""
    table = []
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        table.append(c)
    crc = 0xFFFFFFFF
    for byte in data:
        crc = table[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def test_the_chosen_crc32c_package_passes_its_check_value():
    assert codec.CRC32C_BACKEND in ("crc32c-rs", "crc32c")
    assert codec.crc32c_value(b"123456789") == 0xE3069283
    assert codec.crc32c_value(b"") == 0


def test_the_faster_package_is_kept_unless_the_other_is_ten_percent_faster():
    def rs(data):
        return 0

    def ic(data):
        return 0

    found = [("crc32c-rs", rs), ("crc32c", ic)]

    def costs(rs_cost, ic_cost):  # what timing each would give (no clock in this test)
        return lambda fn, probe: {rs: rs_cost, ic: ic_cost}[fn]

    assert codec._fastest(found, costs(100, 50)) == ("crc32c", ic)  # crc32c-rs on tables (no PMULL)
    assert codec._fastest(found, costs(100, 95)) == ("crc32c-rs", rs)  # within 10 %: stays put
    assert codec._fastest(found, costs(77, 100)) == ("crc32c-rs", rs)
    assert codec._fastest(found[1:], costs(1, 100)) == ("crc32c", ic)
    with pytest.raises(ImportError, match="no CRC-32C package"):
        codec._fastest([], costs(1, 1))


def test_a_package_that_gives_a_wrong_value_is_not_used(monkeypatch):
    import importlib

    real = importlib.import_module
    broken = type("Broken", (), {"crc32c": staticmethod(lambda data: 0)})
    monkeypatch.setattr(
        importlib, "import_module", lambda name: broken if name == "crc32c_rs" else real(name)
    )
    assert [name for name, _ in codec._crc32c_candidates()] == ["crc32c"]


def test_both_crc32c_packages_agree_on_every_length_offset_and_buffer_kind():
    import crc32c  # the fallback package (a dependency too)

    rng = np.random.default_rng(5)
    blob = rng.integers(0, 256, 300_000, dtype=np.uint8).tobytes()
    lengths = [*range(0, 70), 127, 128, 129, 255, 256, 257, 1023, 4096, 4097, 65_535, 65_536, 200_001]
    for n in lengths:
        for offset in (0, 1, 3, 7, 13):
            view = memoryview(blob)[offset : offset + n]
            expected = crc32c.crc32c(view)
            assert codec.crc32c_value(view) == expected, (n, offset)
            assert codec.crc32c_value(bytes(view)) == expected
            assert codec.crc32c_value(bytearray(view)) == expected
    for n in (0, 1, 5, 31, 64, 100):
        assert codec.crc32c_value(blob[:n]) == _crc32c_pure(blob[:n])


def test_a_grab_buffer_is_checked_in_place_as_its_bytes_are():
    grabbed = codec.grab_buffer((37, 53, 3))
    grabbed[...] = np.random.default_rng(2).integers(0, 256, grabbed.shape, dtype=np.uint8)
    payload = codec.encode(grabbed, codec.RAW)
    assert payload is codec.raw_payload(grabbed)  # the very buffer, no copy
    assert codec.checksum(payload) == f"{_crc32c_pure(grabbed.tobytes()):08x}"


@dataclasses.dataclass
class _Point:
    x: float


def _old_dumps(meta) -> bytes:
    """What the publisher wrote before (the standard library)."""
    return json.dumps(meta, separators=(",", ":"), default=str).encode()


def test_metadata_json_reads_back_as_the_standard_librarys_did():
    meta = {
        "frame_id": "run:3:cam0:color",
        "step": 3,
        "capture_ns": 1_765_000_000_123_456_789,
        "exposure_us": np.float64(8000.5),  # a float subclass: a number, as json wrote it
        "gain": np.float32(2.0),  # not a float: its str, as json wrote it
        "device_sequence": np.int64(12),
        "auto": np.bool_(True),
        "shape": (720, 1280, 3),
        "settings": {"fps": 30.0, "nested": [1, 2.5, None, True, {"deep": "é"}]},
        "path": Path("/tmp/x"),
        "when": datetime.datetime(2026, 12, 17, 23, 0, 1),
        "point": _Point(1.5),
        "small": 1e-300,
        "big_float": 1e16,
    }
    new, old = meta_json.dumps(meta), _old_dumps(meta)
    assert isinstance(new, bytes)
    assert json.loads(new) == json.loads(old)
    assert meta_json.loads(new) == json.loads(old) == meta_json.loads(old)


def test_what_orjson_refuses_is_written_and_read_by_the_standard_library():
    deep: list = []
    for _ in range(300):  # past orjson's nesting limit (254)
        deep = [deep]
    for meta in ({"huge": 2**70}, {1: "int key"}, {"deep": deep}):
        assert json.loads(meta_json.dumps(meta)) == json.loads(_old_dumps(meta))
    # an older agent's NaN and a big integer are read as before, not refused
    old = b'{"exposure_us":NaN,"huge":1180591620717411303424,"x":Infinity}'
    got = meta_json.loads(old)
    assert np.isnan(got["exposure_us"]) and got["huge"] == 2**70 and got["x"] == float("inf")
    assert meta_json.loads(memoryview(b'{"a":1}')) == {"a": 1}
    assert meta_json.loads('{"a":1}') == {"a": 1}


def test_a_nan_is_written_as_null_which_every_json_reader_takes():
    assert json.loads(meta_json.dumps({"gain": float("nan"), "x": 1})) == {"gain": None, "x": 1}


@pytest.mark.parametrize("bad", [b"", b"{", b"not json", b"\xff\xfe", b'{"a":1,}'])
def test_metadata_that_is_not_json_raises_value_error_as_before(bad):
    with pytest.raises(ValueError):
        json.loads(bad)
    with pytest.raises(ValueError):
        meta_json.loads(bad)
