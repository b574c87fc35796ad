"""Hostile input through the real doors of a running simulated rig: HTTP (uvicorn) and Zenoh.

A spy on every device method records each argument the drivers receive: NaN/inf never gets there.
The same bad input gets the same error category over both transports; nothing goes unanswered."""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import socket
import time
from typing import Any

import httpx
import pytest
import zenoh

from agent.bus import recv_timeout, zenoh_config
from agent.config import load_config
from agent.daemon import Agent
from agent.validation import MAX_JSON_BYTES, non_finite
from agent.web.server import BODY_DEADLINE_S
from tests.support import wait_for
from tests.web.conftest import write_rig

SPIED = ("rotate_to", "move_to", "configure", "home", "fire", "arm", "grab", "rotate_by", "move_by")


class DriverSpy:
    """Wraps the public methods of each device and records the numbers it is handed."""

    def __init__(self, agent: Agent):
        self.calls: list[tuple[str, str, Any]] = []
        for name, dev in agent.devices.items():
            for method in SPIED:
                original = getattr(dev, method, None)
                if callable(original):
                    setattr(dev, method, self._wrap(name, method, original))

    def _wrap(self, device: str, method: str, original: Any) -> Any:
        @functools.wraps(original)
        def spy(*args: Any, **kwargs: Any) -> Any:
            values = [a.__dict__ if dataclasses.is_dataclass(a) else a for a in (*args, *kwargs.values())]
            values = [v for v in values if isinstance(v, (int, float, dict, list, tuple))]
            self.calls.append((device, method, values))
            return original(*args, **kwargs)

        return spy

    def non_finite(self) -> list[Any]:
        return [(d, m, v) for d, m, v in self.calls if non_finite(v)]


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    agent = Agent(load_config(write_rig(tmp_path_factory.mktemp("doors"))))
    agent.start()
    spy = DriverSpy(agent)
    session = zenoh.open(zenoh_config("peer", connect=[agent.config.zenoh.listen[0]]))
    try:
        yield agent, spy, session
    finally:
        session.close()
        agent.shutdown()


@pytest.fixture()
def client(rig):
    agent = rig[0]
    headers = {"Authorization": f"Bearer {agent.web.token}", "Content-Type": "application/json"}
    with httpx.Client(base_url=agent.web.url, headers=headers, timeout=20) as c:
        yield c


def zenoh_raw(session: zenoh.Session, agent: Agent, command: str, payload: bytes) -> dict[str, Any]:
    """The reply to a raw payload, ok or error; a missing reply fails the test (never silence)."""
    replies = session.get(agent.keys.cmd(command), payload=payload, timeout=10.0)
    reply = recv_timeout(replies, 12.0)
    assert reply is not None, f"no reply to {command} {payload[:80]!r}"
    if reply.ok is not None:
        return json.loads(reply.ok.payload.to_bytes())
    return json.loads(reply.err.payload.to_bytes())


# (HTTP method, path, Zenoh command, Zenoh extra args, raw JSON body with the bad value)
HOSTILE = [
    ("POST", "/api/runs", "start", {}, '{"plan": "sweep", "params": {"start_deg": NaN}}'),
    ("POST", "/api/runs", "start", {}, '{"plan": "sweep", "params": {"start_deg": Infinity}}'),
    ("POST", "/api/runs", "start", {}, '{"plan": "sweep", "params": {"start_deg": 1e309}}'),
    ("POST", "/api/runs", "start", {}, '{"plan": "sweep", "params": {"start_deg": "NaN"}}'),
    ("POST", "/api/runs", "start", {}, '{"plan": "sweep", "params": {"step_deg": 1e-320}}'),
    ("POST", "/api/runs", "start", {}, '{"plan": "sweep", "params": {"views": true}}'),
    ("PUT", "/api/cameras/cam0/settings", "camera_settings", {"camera": "cam0"}, '{"exposure_us": NaN}'),
    ("PUT", "/api/cameras/cam0/settings", "camera_settings", {"camera": "cam0"}, '{"exposure_us": true}'),
    (
        "PUT",
        "/api/cameras/cam0/settings",
        "camera_settings",
        {"camera": "cam0"},
        '{"white_balance_k": "1e3"}',
    ),
    ("PUT", "/api/cameras/cam0/settings", "camera_settings", {"camera": "cam0"}, '{"white_balance_k": 1000}'),
    ("PUT", "/api/cameras/cam0/settings", "camera_settings", {"camera": "cam0"}, '{"gain": -Infinity}'),
    (
        "PUT",
        "/api/cameras/cam0/settings",
        "camera_settings",
        {"camera": "cam0"},
        '{"width": 640.5, "height": 480}',
    ),
    ("POST", "/api/devices/turntable/move", "move", {"device": "turntable"}, '{"angle_deg": NaN}'),
    ("POST", "/api/devices/turntable/move", "move", {"device": "turntable"}, '{"angle_deg": 1e309}'),
    ("POST", "/api/devices/turntable/move", "move", {"device": "turntable"}, '{"angle_deg": "NaN"}'),
    ("POST", "/api/devices/turntable/move", "move", {"device": "turntable"}, '{"angle_deg": 1e-320}'),
    ("POST", "/api/devices/gantry/move", "move", {"device": "gantry"}, '{"x": NaN}'),
    ("POST", "/api/devices/gantry/move", "move", {"device": "gantry"}, '{"z": -Infinity, "relative": true}'),
]


def test_bad_numbers_never_reach_a_driver_and_both_doors_answer_alike(rig, client):
    agent, spy, session = rig
    before = len(spy.calls)
    for method, path, command, extra, body in HOSTILE:
        r = client.request(method, path, content=body)
        assert r.status_code == 422, (path, body, r.status_code, r.text)
        http_error = r.json()["error"]
        args = {**extra, **json.loads(body)}
        reply = zenoh_raw(session, agent, command, json.dumps(args).encode())  # Python writes NaN
        assert reply["ok"] is False, (command, body, reply)
        assert reply["error"] == http_error, (body, http_error, reply)  # one category per bad input
        assert len(reply["message"]) < 400 and len(r.text) < 2000
    assert not agent.engine.busy()
    assert spy.calls[before:] == []  # nothing reached a device
    # good input does reach the drivers through the same spies (so the check above can fail)
    assert client.post("/api/devices/turntable/move", json={"angle_deg": 30.0}).status_code == 200
    assert client.put("/api/cameras/cam0/settings", json={"white_balance_k": 4000}).status_code == 200
    assert {m for _, m, _ in spy.calls[before:]} >= {"rotate_to", "configure"}
    assert spy.non_finite() == []


def test_a_run_with_parameters_commands_only_finite_angles(rig, client):
    agent, spy, _ = rig
    before = len(spy.calls)
    r = client.post("/api/runs", json={"plan": "sweep", "params": {"views": 4, "start_deg": 10.0}})
    assert r.status_code == 200, r.text
    assert agent.engine.wait(30.0)
    angles = [v[0] for d, m, v in spy.calls[before:] if m == "rotate_to" and d == "turntable"]
    assert [round(a, 6) % 360 for a in angles[:4]] == [10.0, 100.0, 190.0, 280.0]  # views=4: 90 deg steps
    assert spy.non_finite() == []


def test_origin_null_and_other_sites_are_refused(client):
    for origin in ("null", "http://evil.example", "file://", "x"):
        r = client.post("/api/run/pause", headers={"Origin": origin})
        assert r.status_code == 403, (origin, r.text)
    assert (
        client.post("/api/run/pause", headers={"Origin": str(client.base_url).rstrip("/")}).status_code != 403
    )


def test_a_lying_content_length_does_not_hold_the_connection(rig):
    web = rig[0].web
    with socket.create_connection(("127.0.0.1", web.port), timeout=30) as sock:
        start = time.monotonic()
        sock.sendall(
            b"POST /api/run/abort HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b"Authorization: Bearer " + web.token.encode() + b'\r\nContent-Length: 5000\r\n\r\n{"reason":'
        )
        answer = b""
        while chunk := sock.recv(4096):
            answer += chunk
        held = time.monotonic() - start
    assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
    assert held < BODY_DEADLINE_S + 5, held


def test_bodies_deep_huge_or_broken_get_a_clear_4xx(client):
    cases = [
        ("[" * 20_000 + "]" * 20_000, 422),  # 40 KB, far past Python's recursion limit
        ('{"reason": ' + "[" * 200 + "]" * 200 + "}", 422),
        ("{not json", 422),
        ("\xff\xfe", 422),
        ('{"reason": "' + "r" * (MAX_JSON_BYTES + 10) + '"}', 413),
        ('{"reason": "' + "r" * 60_000 + '"}', 422),
        ("[1, 2, 3]", 422),
    ]
    for body, status in cases:
        r = client.post("/api/run/abort", content=body.encode("utf-8", "surrogateescape"))
        assert r.status_code == status, (body[:40], r.status_code, r.text[:300])
        assert len(r.content) < 2000, (body[:40], len(r.content))  # a 60 KB value is not echoed
    r = client.put("/api/cameras/cam0/settings", content=json.dumps({"preset": "p" * 60_000}))
    assert r.status_code == 422 and len(r.content) < 2000


def test_zenoh_answers_every_hostile_payload(rig):
    agent, _, session = rig
    cases = [
        (b"[" * 30_000 + b"]" * 30_000, "nested deeper"),
        (b'{"limit": ' + b"[" * 100 + b"]" * 100 + b"}", "nested deeper"),
        (b"x" * (MAX_JSON_BYTES + 1), "byte limit"),
        (b"{not json", "not valid JSON"),
        (b"\xff\xfe\x00", "not"),
        (b"[1, 2]", "JSON object"),
        (b'"just a string"', "JSON object"),
        (b'{"limit": NaN}', "limit"),
        (b'{"limit": true}', "limit"),
        (b'{"limit": "5"}', "limit"),
        (b'{"limit": 1e999}', "limit"),
    ]
    for payload, words in cases:
        reply = zenoh_raw(session, agent, "events", payload)
        assert reply["ok"] is False and reply["error"] == "ArgumentError", (payload[:40], reply)
        assert words in reply["message"] and len(reply["message"]) < 400, (payload[:40], reply)
    ok = zenoh_raw(session, agent, "events", b'{"limit": 2}')
    assert ok["ok"] is True and len(ok["result"]) <= 2


def test_unknown_commands_are_answered_with_a_short_error(rig):
    agent, _, session = rig
    reply = zenoh_raw(session, agent, "x" * 3000, b"{}")
    assert reply["ok"] is False and len(reply["message"]) < 400
    assert math.isfinite(len(reply["message"]))


def test_hostile_acknowledgements_are_ignored_and_good_ones_still_work(rig, client):
    agent, _, session = rig
    if not len(agent.spool):  # frames of a run nobody recorded (no host in this test rig)
        assert client.post("/api/runs", json={"plan": "sweep", "params": {"views": 2}}).status_code == 200
        assert agent.engine.wait(30.0)
    ids = agent.spool.frame_ids()
    assert ids
    for payload in (b"[" * 30_000 + b"]" * 30_000, b"\xff", b'{"frame_ids": 5}', b"{}", b"null"):
        session.put(agent.keys.ack, payload)
    session.put(agent.keys.ack, json.dumps({"frame_ids": ids[:1]}).encode())
    wait_for(lambda: ids[0] not in agent.spool, 10, "the good acknowledgement")
    assert all(i in agent.spool for i in ids[1:])
