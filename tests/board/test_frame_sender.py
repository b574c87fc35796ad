"""The agent's sender thread: frames reach the bus in order, a caller waits (bounded) for room, a frame
that cannot be put is reported and, spooled, re-sent; the grab buffer is the payload all the way."""

from __future__ import annotations

import json
import threading
import time
from types import SimpleNamespace

import numpy as np
import zenoh

from agent import codec
from agent.bus import Keys, recv_timeout, zenoh_config
from agent.capture.spool import Spool
from agent.drivers.base import Frame, FrameSet
from agent.frame_sender import FrameSender
from agent.publisher import FramePublisher
from tests.support import free_port, wait_for


def _sender(put, depth: int = 2):
    unsent: list[tuple[str, str]] = []
    sender = FrameSender(put, lambda meta, why: unsent.append((meta["frame_id"], why)), depth=depth)
    return sender, unsent


def test_frames_are_put_in_order_and_flush_waits_for_them():
    seen: list[str] = []
    sender, unsent = _sender(lambda meta, payload: seen.append(meta["frame_id"]))
    try:
        for k in range(20):
            assert sender.submit({"frame_id": f"f{k}"}, b"x", timeout_s=10.0)
        assert sender.flush(10.0)
        assert seen == [f"f{k}" for k in range(20)] and sender.pending == 0 and not unsent
    finally:
        sender.close(5.0)


def test_a_failed_put_is_reported_and_the_next_frames_still_go():
    seen: list[str] = []

    def put(meta, payload) -> None:
        if meta["frame_id"] == "f1":
            raise RuntimeError("link down")
        seen.append(meta["frame_id"])

    sender, unsent = _sender(put)
    try:
        for k in range(3):
            sender.submit({"frame_id": f"f{k}"}, b"x", timeout_s=10.0)
        assert sender.flush(10.0)
        assert seen == ["f0", "f2"] and unsent == [("f1", "RuntimeError: link down")]
        assert sender.sent == 2 and sender.unsent == 1
    finally:
        sender.close(5.0)


def test_a_full_queue_holds_the_caller_back_then_reports_the_frame_it_could_not_queue():
    gate = threading.Event()
    sender, unsent = _sender(lambda meta, payload: gate.wait(10.0), depth=1)
    try:
        assert sender.submit({"frame_id": "f0"}, b"x", timeout_s=5.0)  # being put (blocked)
        wait_for(lambda: sender._queue.empty(), 5, "the first frame taken by the sender")
        assert sender.submit({"frame_id": "f1"}, b"x", timeout_s=5.0)  # queued
        assert not sender.submit({"frame_id": "f2"}, b"x", timeout_s=0.2)  # no room: reported
        assert unsent == [("f2", "the bus took no frame for 0 s")]
        assert not sender.flush(0.1)  # f0 and f1 still on their way
        gate.set()
        assert sender.flush(10.0) and sender.sent == 2
    finally:
        gate.set()
        sender.close(5.0)
    assert not sender.submit({"frame_id": "f3"}, b"x", timeout_s=1.0)  # closed: reported, not lost
    assert unsent[-1] == ("f3", "the publisher is closed")


def _config() -> SimpleNamespace:
    return SimpleNamespace(
        frame_encoding="raw",
        png_compression=1,
        preview_width=64,
        preview_quality=70,
        preview_max_fps=0.001,
        checksum="crc32c",
    )


def test_the_grab_buffer_is_the_payload_and_a_frame_the_bus_refused_is_re_sent_from_the_spool(tmp_path):
    port = free_port()
    agent = zenoh.open(zenoh_config("peer", [f"tcp/127.0.0.1:{port}"], [], False))
    host = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"], False))
    publisher = FramePublisher(agent, Keys("phenorig", "sender"), Spool(tmp_path / "spool", 10**7), _config())
    real_put, failed = publisher._put, []

    def flaky_put(meta, payload) -> None:  # the bus refuses the first frame once (a link going down)
        if meta["step"] == 0 and not failed:
            failed.append(meta["frame_id"])
            raise zenoh.ZError("link closed")
        real_put(meta, payload)

    publisher._sender._put = flaky_put
    sub = host.declare_subscriber("phenorig/sender/frames/**", zenoh.handlers.FifoChannel(16))
    try:
        time.sleep(0.3)
        run = SimpleNamespace(run_id="r1", plan_name="sweep", steps=[0, 1], expected_frames=2)
        grabbed = []
        for step in (0, 1):
            image = codec.grab_buffer((16, 24, 3), np.uint8)
            image[...] = step + 7
            grabbed.append(image)
            fs = FrameSet("cam0", f"t{step}", {"color": Frame("color", image, time.time_ns(), step)}, {})
            [(_, payload)] = publisher.prepare(run, SimpleNamespace(index=step), fs, {})
            assert payload is codec.raw_payload(image)  # the grab buffer itself: no copy on the agent
            publisher.publish_frameset(run, SimpleNamespace(index=step), fs, {})
        assert publisher.flush(10.0) and publisher.unsent == 1 and failed == ["r1:0:cam0:color"]
        first = recv_timeout(sub.handler, 10.0)
        assert json.loads(first.attachment.to_bytes())["step"] == 1  # step 0 was refused, step 1 went
        assert publisher.resend_pending(older_than_s=30.0) == 1  # only the refused one is due now
        again = recv_timeout(sub.handler, 10.0)
        meta = json.loads(again.attachment.to_bytes())
        assert meta["frame_id"] == "r1:0:cam0:color" and codec.verify(again.payload.to_bytes(), meta)
        assert again.payload.to_bytes() == grabbed[0].tobytes()
    finally:
        sub.undeclare()
        publisher.close()
        agent.close()
        host.close()


def test_depth_zero_puts_on_the_caller_and_still_reports_a_refused_frame():
    callers: list[str] = []

    def put(meta, payload) -> None:
        callers.append(threading.current_thread().name)
        if meta["frame_id"] == "f1":
            raise RuntimeError("link down")

    sender, unsent = _sender(put, depth=0)
    assert sender.submit({"frame_id": "f0"}, b"x", timeout_s=1.0)
    assert not sender.submit({"frame_id": "f1"}, b"x", timeout_s=1.0)
    assert sender.flush(0.1) and sender.pending == 0
    sender.close(1.0)
    assert callers == [threading.current_thread().name] * 2 and unsent == [("f1", "RuntimeError: link down")]
