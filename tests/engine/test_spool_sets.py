"""Frame sets in the spool: one file and one flush per set, acknowledged frame by frame, all or nothing
when the spool is full, torn sets quarantined, and grab buffers spooled as they are."""

from __future__ import annotations

import numpy as np
import pytest

from agent import codec
from agent.capture.spool import Spool
from agent.errors import SpoolFull


def meta(step: int, stream: str, run_id: str = "r1") -> dict:
    return {
        "frame_id": f"{run_id}:{step}:cam0:{stream}",
        "run_id": run_id,
        "step": step,
        "camera": "cam0",
        "stream": stream,
    }


def a_set(step: int, run_id: str = "r1") -> list[tuple[dict, bytes]]:
    return [
        (meta(step, "color", run_id), b"c" * 300 + bytes([step])),
        (meta(step, "depth", run_id), b"d" * 200),
    ]


def test_a_set_is_one_file_and_acknowledged_frame_by_frame(tmp_path):
    spool = Spool(tmp_path, max_bytes=10**6)
    assert spool.put_set(a_set(0)) == [True, True]
    [file] = list((tmp_path / "r1").iterdir())
    assert file.name == "00000000.cam0.color+depth.frame"
    assert spool.ack(["r1:0:cam0:color"]) == 1 and file.exists()  # depth is still waiting
    assert [(m["stream"], p) for m, p in spool.pending()] == [("depth", b"d" * 200)]
    assert spool.used_bytes == 200
    assert spool.ack(["r1:0:cam0:depth"]) == 1 and not file.exists() and spool.used_bytes == 0


def test_sets_survive_a_restart_in_capture_order_and_a_redone_step_keeps_its_first_copy(tmp_path):
    spool = Spool(tmp_path, max_bytes=10**6)
    for step in range(3):
        spool.put_set(a_set(step))
    spool.ack(["r1:1:cam0:color"])
    again = Spool(tmp_path, max_bytes=10**6)
    got = [(m["step"], m["stream"]) for m, _ in again.pending()]
    # after a restart the frame acknowledged from a still-present file is offered again (the host
    # de-duplicates by identity): nothing unacknowledged is ever missing
    assert got[:2] == [(0, "color"), (0, "depth")] and (1, "depth") in got and len(got) >= 5
    assert again.put_set(a_set(2)) == [False, False]
    assert [p for m, p in again.pending() if m["step"] == 2] == [b"c" * 300 + bytes([2]), b"d" * 200]


def test_a_full_spool_refuses_the_whole_set_and_writes_nothing(tmp_path):
    spool = Spool(tmp_path, max_bytes=700)
    assert spool.put_set(a_set(0)) == [True, True]  # 501 bytes
    with pytest.raises(SpoolFull) as err:
        spool.put_set(a_set(1))
    assert err.value.needed == 501 and len(spool) == 2
    assert sorted(p.name for p in (tmp_path / "r1").iterdir()) == ["00000000.cam0.color+depth.frame"]


def test_a_set_with_one_torn_frame_is_quarantined_whole_and_never_published(tmp_path):
    spool = Spool(tmp_path, max_bytes=10**6)
    spool.put_set(a_set(0))
    spool.put_set(a_set(1))
    path = tmp_path / "r1" / "00000001.cam0.color+depth.frame"
    data = bytearray(path.read_bytes())
    data[-5] ^= 0xFF  # inside the depth payload
    path.write_bytes(bytes(data))
    again = Spool(tmp_path, max_bytes=10**6)
    assert [(t.step, t.why) for t in again.torn] == [(1, "payload does not match its checksum (torn write)")]
    assert {m["step"] for m, _ in again.pending()} == {0}
    short = tmp_path / "r1" / "00000000.cam0.color+depth.frame"
    short.write_bytes(short.read_bytes()[:-50])  # cut mid-payload (a power cut before the flush)
    assert [t.step for t in Spool(tmp_path, max_bytes=10**6).torn] == [0]


def test_a_set_repeating_an_identity_is_refused(tmp_path):
    spool = Spool(tmp_path, max_bytes=10**6)
    with pytest.raises(ValueError, match="distinct"):
        spool.put_set([(meta(0, "color"), b"a"), (meta(0, "color"), b"b")])
    assert len(spool) == 0


def test_a_grab_buffer_is_its_own_payload_and_spools_byte_for_byte(tmp_path):
    image = codec.grab_buffer((48, 64, 3), np.uint8)
    image[...] = np.arange(image.size, dtype=np.uint32).reshape(image.shape) % 251
    payload = codec.encode(image, codec.RAW)
    assert isinstance(payload, bytearray) and np.shares_memory(np.frombuffer(payload, np.uint8), image)
    assert codec.encode(image[:, :10], codec.RAW) == np.ascontiguousarray(image[:, :10]).tobytes()
    spool = Spool(tmp_path, max_bytes=10**6)
    spool.put_set([(meta(0, "color"), payload)])
    [(m, back)] = list(Spool(tmp_path, max_bytes=10**6).pending())
    assert m["checksum"] == codec.checksum(image.tobytes())
    assert np.array_equal(codec.decode(back, codec.RAW, "uint8", [48, 64, 3]), image)
