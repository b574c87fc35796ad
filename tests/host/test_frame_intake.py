"""The host's receive path: checksums on a worker while the next frame is taken, frames handed on in
order and only after their own check; the recorder neither stores nor acknowledges a frame whose check is still
running, and a bad checksum ends as it always did (refused, counted, not acknowledged)."""

from __future__ import annotations

import json
import threading
import time
from concurrent.futures import Future
from types import SimpleNamespace

import numpy as np
import pytest
import zenoh

from agent import codec
from agent.bus import recv_timeout, zenoh_config
from agent.errors import StorageError
from host.frame_intake import FrameIntake, IncomingFrame, receive_lane
from host.recorder import Recorder
from tests.faults.test_recorder_storage import RIG, RUN, frame
from tests.support import free_port, wait_for


@pytest.fixture
def link():
    """(agent session, host session) on loopback TCP."""
    port = free_port()
    agent = zenoh.open(zenoh_config("peer", [f"tcp/127.0.0.1:{port}"], [], False))
    host = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"], False))
    yield agent, host
    agent.close()
    host.close()


def _frames(n: int) -> list[tuple[dict, bytes]]:
    rng = np.random.default_rng(11)
    return [frame(k, rng) for k in range(n)]


def _samples(link, items: list[tuple[dict, bytes | None]]) -> list:
    """Real Zenoh samples of these (metadata, payload) pairs (metadata None: no attachment)."""
    agent, host = link
    sub = host.declare_subscriber(f"phenorig/{RIG}/frames/**", zenoh.handlers.FifoChannel(64))
    pub = agent.declare_publisher(f"phenorig/{RIG}/frames/cam0/color")
    time.sleep(0.3)
    for meta, payload in items:
        pub.put(payload, attachment=None if meta is None else json.dumps(meta).encode())
    got = [recv_timeout(sub.handler, 10.0) for _ in items]
    sub.undeclare()
    pub.undeclare()
    assert all(s is not None for s in got), "a sample did not arrive"
    return got


def _replay(samples: list) -> SimpleNamespace:
    """A channel holding these samples (so the test decides what is waiting when)."""
    waiting = list(samples)
    return SimpleNamespace(try_recv=lambda: waiting.pop(0) if waiting else None)


def test_frames_are_handed_on_in_order_after_their_check_and_nothing_taken_is_dropped(link):
    items = _frames(4)
    bad_meta, bad_payload = items[2]
    items[2] = (bad_meta, bad_payload[:-1] + bytes([bad_payload[-1] ^ 1]))  # one bit flipped
    samples = _samples(link, [*items, (None, b"no metadata")])
    handed: list[tuple[int, bool]] = []
    refused: list[str] = []
    stop = threading.Event()
    intake = FrameIntake()

    def handle(f: IncomingFrame) -> None:
        handed.append((f.meta["step"], f.matches(), f._check is not None))
        if len(handed) == 3:
            stop.set()  # the frame taken ahead of this one is still handed on

    try:
        receive_lane(_replay(samples), intake, handle, lambda s, e: refused.append(str(e)), stop, poll_s=0.01)
    finally:
        intake.close()
    # checked on the worker while the next frame was taken; the last one (nothing behind it) in place
    assert handed == [(0, True, True), (1, True, True), (2, False, True), (3, True, False)]
    assert refused == []  # stopped before the sample without metadata was taken: it stays unread
    stop.clear()
    intake = FrameIntake()
    try:
        lone = _replay(samples[-1:])
        receive_lane(
            lone, intake, handle, lambda s, e: (refused.append(str(e)), stop.set()), stop, poll_s=0.01
        )
    finally:
        intake.close()
    assert refused == ["frame on phenorig/rostore/frames/cam0/color has no metadata attachment"]


def test_a_check_that_does_not_finish_is_a_storage_error_not_a_verdict():
    never: Future = Future()
    stuck = IncomingFrame("k", {"frame_id": "x"}, b"", never)
    with pytest.raises(StorageError, match="checksum not finished within 0 s"):
        stuck.matches(timeout_s=0.05)


def test_the_recorder_stores_and_acknowledges_a_frame_only_once_its_check_has_finished(
    link, tmp_path, monkeypatch
):
    agent, host = link
    gate = threading.Event()
    real_verify = codec.verify

    def gated_verify(payload, meta):  # the check of step 1 is held back until the test lets it go
        if meta.get("step") == 1:
            assert gate.wait(20.0)
        return real_verify(payload, meta)

    monkeypatch.setattr(codec, "verify", gated_verify)
    acked: list[str] = []
    ack_sub = agent.declare_subscriber(
        f"phenorig/{RIG}/ack", lambda s: acked.extend(json.loads(s.payload.to_bytes())["frame_ids"])
    )
    pub = agent.declare_publisher(
        f"phenorig/{RIG}/frames/cam0/color", congestion_control=zenoh.CongestionControl.BLOCK
    )
    recorder = Recorder(tmp_path / "out", host, rig=RIG, ack_period_s=0.02)
    items = _frames(4)
    meta3, payload3 = items[3]
    items[3] = (meta3, payload3[:-1] + bytes([payload3[-1] ^ 1]))  # corrupt in transit
    try:
        time.sleep(0.5)
        send = lambda k: pub.put(items[k][1], attachment=json.dumps(items[k][0]).encode())  # noqa: E731
        send(0)
        wait_for(lambda: acked == [f"{RUN}:0:cam0:color"], 20, "step 0 acknowledged")
        send(1)
        time.sleep(0.5)  # step 1's check is still held: neither stored nor acknowledged
        assert acked == [f"{RUN}:0:cam0:color"] and recorder.frames_stored == 1
        gate.set()
        wait_for(lambda: len(acked) == 2, 20, "step 1 acknowledged once its check finished")
        send(2)
        send(3)
        wait_for(lambda: recorder.errors == 1 and len(acked) == 3, 20, "step 2 stored, step 3 refused")
        time.sleep(0.3)
        assert f"{RUN}:3:cam0:color" not in acked and recorder.frames_stored == 3
        assert recorder.runs[(RIG, RUN)].rejected == 1
    finally:
        gate.set()
        recorder.close()
        pub.undeclare()
        ack_sub.undeclare()
    lines = (tmp_path / "out" / RIG / RUN / "frames.jsonl").read_text().splitlines()
    assert [json.loads(line)["step"] for line in lines] == [0, 1, 2]


def test_the_recorder_stores_a_payload_it_was_handed_as_a_memoryview(tmp_path):
    """Where a zenoh-python exports ZBytes' buffer, payload_of hands on a memoryview, no copy."""
    from host.recorder import RunWriter

    writer = RunWriter(tmp_path, RIG, RUN)
    try:
        meta, payload = _frames(1)[0]
        assert writer.store(meta, memoryview(payload))
        image = np.arange(48 * 64 * 3, dtype=np.uint8).reshape(48, 64, 3)
        raw = codec.raw_payload(image)
        meta = {**meta, "frame_id": f"{RUN}:1:cam0:color", "step": 1, "encoding": codec.RAW}
        meta["checksum"] = codec.checksum(raw)
        assert writer.store(meta, memoryview(raw))
    finally:
        writer.close()
    assert writer.stored == {f"{RUN}:0:cam0:color", f"{RUN}:1:cam0:color"}
    assert (writer.path / "frames" / "00000_cam0_color.png").read_bytes() == payload


def test_without_workers_every_check_runs_in_place(link):
    samples = _samples(link, _frames(3))
    stop = threading.Event()
    intake = FrameIntake(workers=0)
    handed: list[tuple[int, bool, bool]] = []
    try:
        receive_lane(
            _replay(samples),
            intake,
            lambda f: handed.append((f.meta["step"], f.matches(), f._check is None)),
            lambda s, e: None,
            stop,
            poll_s=0.01,
            until=lambda: len(handed) == 3,
        )
    finally:
        intake.close()
    assert handed == [(0, True, True), (1, True, True), (2, True, True)]
