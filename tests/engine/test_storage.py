"""Journal and spool on disk: fsynced records, torn tails and torn frames found on start-up."""

from __future__ import annotations

import threading

import pytest

from agent.capture.journal import Journal
from agent.capture.spool import Spool
from agent.errors import SpoolFull


def manifest(run_id: str = "r1") -> dict:
    return {"run_id": run_id, "plan_name": "p", "plan": {}, "expected_frames": 4, "step_count": 4}


def meta(step: int, run_id: str = "r1", camera: str = "cam0", stream: str = "color") -> dict:
    return {
        "frame_id": f"{run_id}:{step}:{camera}:{stream}",
        "run_id": run_id,
        "step": step,
        "camera": camera,
        "stream": stream,
    }


def test_journal_records_steps_and_states_and_finds_unfinished_runs(tmp_path):
    j = Journal(tmp_path)
    rj = j.create(manifest("r1"))
    rj.state("running")
    for i in (0, 1, 2):
        rj.step(i, frames=2)
    rj.close()
    done = j.create(manifest("r2"))
    done.state("running")
    done.state("completed")
    done.close()
    [run] = j.unfinished()
    assert run.run_id == "r1" and run.state == "running" and run.next_step == 3 and run.frames == 6
    with pytest.raises(Exception, match="already exists"):
        j.create(manifest("r1"))


def test_old_finished_journals_are_pruned_unfinished_ones_kept(tmp_path):
    j = Journal(tmp_path)
    for i in range(5):
        rj = j.create({**manifest(f"r{i}"), "created_ns": i})
        rj.state("running")
        if i != 1:
            rj.state("completed")
        rj.close()
    assert j.prune(keep_finished=2) == 2
    assert sorted(r.run_id for r in j.runs()) == ["r1", "r3", "r4"]


def test_journal_next_step_has_no_gaps(tmp_path):
    j = Journal(tmp_path)
    rj = j.create(manifest())
    for i in (0, 1, 3):  # step 2 never completed (it cannot happen, but a resume must not skip it)
        rj.step(i, 1)
    rj.close()
    assert j.unfinished()[0].next_step == 2


@pytest.mark.parametrize("damage", ["cut", "flip"])
def test_a_torn_journal_tail_is_cut_off_and_appends_continue(tmp_path, damage):
    j = Journal(tmp_path)
    rj = j.create(manifest())
    rj.state("running")
    rj.step(0, 1)
    rj.step(1, 1)
    rj.close()
    path = j.path_of("r1")
    raw = path.read_bytes()
    if damage == "cut":  # power cut in the middle of writing the last line
        path.write_bytes(raw[:-7])
    else:  # a flipped byte in the last line: its CRC no longer matches
        i = raw.rindex(b'"step":1')
        path.write_bytes(raw[:i] + b'"step":7' + raw[i + 8 :])
    run = j.load(path)
    assert run.completed_steps == {0} and run.next_step == 1 and run.torn_lines == 1
    rj = j.reopen("r1")
    rj.step(1, 1)
    rj.close()
    assert j.load(path).completed_steps == {0, 1} and j.load(path).torn_lines == 0


def test_spool_is_bounded_and_full_raises_with_the_room_needed(tmp_path):
    spool = Spool(tmp_path, max_bytes=2500)
    assert spool.put(meta(0), b"a" * 1000) and spool.put(meta(1), b"b" * 1000)
    assert not spool.put(meta(1), b"other")  # same identity: the first copy is kept
    with pytest.raises(SpoolFull, match="full") as err:
        spool.put(meta(2), b"c" * 1000)
    assert err.value.needed == 1000 and len(spool) == 2
    waiter = threading.Thread(target=lambda: spool.wait_for_room(1000, 5))
    waiter.start()
    assert spool.ack(["r1:0:cam0:color", "unknown"]) == 1
    waiter.join(5)
    assert not waiter.is_alive()
    assert spool.put(meta(2), b"c" * 1000)
    assert [m["step"] for m, _ in spool.pending()] == [1, 2]
    assert [p for _, p in spool.pending("r1")] == [b"b" * 1000, b"c" * 1000]


def test_spool_survives_a_restart_in_capture_order(tmp_path):
    spool = Spool(tmp_path, max_bytes=10**6)
    for step in (10, 2, 1):
        spool.put(meta(step), f"payload {step}".encode())
    again = Spool(tmp_path, max_bytes=10**6)
    assert [m["step"] for m, _ in again.pending()] == [1, 2, 10]
    assert again.used_bytes == spool.used_bytes and not again.torn
    again.ack(again.frame_ids("r1"))
    assert len(Spool(tmp_path, max_bytes=10**6)) == 0 and not (tmp_path / "r1").exists()


def test_torn_spool_entries_are_quarantined_reported_and_never_published(tmp_path):
    spool = Spool(tmp_path, max_bytes=10**6)
    for step in range(4):
        spool.put(meta(step), bytes(range(100)))
    run_dir = tmp_path / "r1"
    # step 1: the file was cut short (a medium that lied about fsync)
    f1 = run_dir / "00000001.cam0.color.frame"
    f1.write_bytes(f1.read_bytes()[:-30])
    # step 2: one flipped bit in the payload
    f2 = run_dir / "00000002.cam0.color.frame"
    data = bytearray(f2.read_bytes())
    data[-5] ^= 0x10
    f2.write_bytes(bytes(data))
    # step 4: a power cut during the write left only the temporary
    (run_dir / "00000004.cam0.color.frame.tmp").write_bytes(b"PHENORIG-SPOOL-1\npartial")
    again = Spool(tmp_path, max_bytes=10**6)
    assert sorted((t.run_id, t.step) for t in again.torn) == [("r1", 1), ("r1", 2), ("r1", 4)]
    whys = {t.step: t.why for t in again.torn}
    assert "checksum" in whys[1] and "checksum" in whys[2] and "interrupted" in whys[4]
    assert [m["step"] for m, _ in again.pending()] == [0, 3]
    assert sorted(p.name for p in run_dir.iterdir()) == [
        "00000000.cam0.color.frame",
        "00000003.cam0.color.frame",
    ]
    assert len(list((tmp_path / "_torn").iterdir())) == 3
    assert again.status()["torn"] == 3 and again.used_bytes == 200


def test_metadata_in_the_spool_carries_the_checksum(tmp_path):
    spool = Spool(tmp_path, max_bytes=10**6)
    spool.put(meta(0), b"abc")
    [(m, payload)] = list(Spool(tmp_path, max_bytes=10**6).pending())
    assert payload == b"abc" and m["checksum"] == "364b3fb7" and m["payload_bytes"] == 3
