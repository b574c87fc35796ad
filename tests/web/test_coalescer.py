"""The SSE coalescer on its own: frames per camera and steps at most every interval, newest winning,
anything else at once and after what was waiting (order kept)."""

from __future__ import annotations

from agent.web.routes.events import Coalescer


def frame(camera: str, seq: int) -> tuple[str, dict]:
    return "frame", {"camera": camera, "sequence": seq}


def test_a_burst_of_frames_sends_the_first_and_keeps_only_the_newest():
    c = Coalescer(interval_s=0.2)
    assert c.offer(*frame("cam0", 1), now=10.0) == [frame("cam0", 1)]
    assert c.offer(*frame("cam0", 2), now=10.05) == []
    assert c.offer(*frame("cam0", 3), now=10.1) == []
    assert c.due(10.15) == []
    assert abs(c.next_slot() - 10.2) < 1e-9
    assert c.due(10.21) == [frame("cam0", 3)]
    assert c.next_slot() is None and c.due(11.0) == []


def test_cameras_and_steps_have_their_own_slots():
    c = Coalescer(interval_s=0.2)
    step = ("event", {"type": "step", "step": 4})
    assert c.offer(*frame("cam0", 1), now=1.0) == [frame("cam0", 1)]
    assert c.offer(*frame("cam1", 1), now=1.01) == [frame("cam1", 1)]
    assert c.offer(*step, now=1.02) == [step]
    assert c.offer("event", {"type": "step", "step": 5}, now=1.03) == []


def test_an_uncoalesced_message_flushes_the_waiting_ones_first():
    c = Coalescer(interval_s=0.2)
    c.offer(*frame("cam0", 1), now=0.0)
    c.offer(*frame("cam0", 2), now=0.01)
    state = ("event", {"type": "state", "to": "completed"})
    assert c.offer(*state, now=0.02) == [frame("cam0", 2), state]
    assert c.pending == {}
    # the flushed frame used the slot: the next one waits again
    assert c.offer(*frame("cam0", 3), now=0.05) == []
