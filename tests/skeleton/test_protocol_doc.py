"""docs/protocol.md cannot drift: every field an agent (and a host recorder) actually puts on the wire
in a simulated run must be in the doc's field tables, and every field the doc lists as always present
must be seen. A real agent process on loopback Zenoh; the fields are collected from what arrives."""

from __future__ import annotations

import json
import re
import threading
import time
from collections import defaultdict

import pytest
import zenoh

from agent.bus import zenoh_config
from tests.support import REPO, free_port, sim_rig_toml, spawn, wait_for

DOC = REPO / "docs" / "protocol.md"
EXTRA = """
[devices.stereo]
driver = "sim.stereo"
scene = "stems"
width = 96
height = 64
baseline_mm = 38.0

[devices.air]
driver = "sim.sensor"

[plans.pair]
kind = "burst"
cameras = ["stereo"]
strobe = "strobe"
frames = 2
rate_hz = 8.0
"""
# nested objects whose keys the doc lists as `object.key`
NESTED = {"frame": ("camera_pose", "strobe", "pose"), "status": ("spool",)}


def documented(doc: str) -> dict[str, dict[str, bool]]:
    """Section -> {field: always present}, from tables under headings "### <section> fields"."""
    out: dict[str, dict[str, bool]] = {}
    for section, body in re.findall(r"^### (.+?) fields\n(.*?)(?=^#)", doc + "\n#", re.S | re.M):
        fields: dict[str, bool] = {}
        for row in re.findall(r"^\| ([^|]+) \|([^|]*)\|", body, re.M):
            names, kind = row
            for name in re.findall(r"`([^`]+)`", names):
                fields[name] = "optional" not in kind and "where" not in kind
        out[section.strip().lower()] = fields
    return out


def keys_of(obj: dict, kind: str) -> set[str]:
    keys = set(obj)
    for name in NESTED.get(kind, ()):
        if isinstance(obj.get(name), dict):
            keys |= {f"{name}.{k}" for k in obj[name]}
    return keys


class Collector:
    def __init__(self, port: int):
        self.session = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"], False))
        self.seen: dict[str, set[str]] = defaultdict(set)
        self.frames: list[dict] = []
        self.ended = 0  # runs seen to end
        self._lock = threading.Lock()
        self._subs = [
            self.session.declare_subscriber("phenorig/doc/frames/**", self._frame),
            self.session.declare_subscriber("phenorig/doc/status", self._status),
            self.session.declare_subscriber("phenorig/doc/events", self._event),
            self.session.declare_subscriber("phenorig/_host/*/status", self._host),
        ]

    def _add(self, kind: str, keys: set[str]) -> None:
        with self._lock:
            self.seen[kind] |= keys

    def _frame(self, sample: zenoh.Sample) -> None:
        meta = json.loads(sample.attachment.to_bytes())
        with self._lock:
            self.frames.append(meta)
        self._add("frame metadata", keys_of(meta, "frame"))

    def _status(self, sample: zenoh.Sample) -> None:
        status = json.loads(sample.payload.to_bytes())
        self._add("status", keys_of(status, "status"))
        if status.get("run"):
            self._add("run progress", set(status["run"]))

    def _event(self, sample: zenoh.Sample) -> None:
        event = json.loads(sample.payload.to_bytes())
        self._add(f"{event['type']} event", set(event))
        if event["type"] == "state" and event["to"] in ("completed", "aborted", "faulted"):
            self.ended += 1
        self._add("run progress", set(event.get("progress") or {}))
        if "manifest" in event:
            self._add("manifest", set(event["manifest"]))
            for step in event["manifest"]["steps"]:
                self._add("step", set(step))

    def _host(self, sample: zenoh.Sample) -> None:
        self._add("recorder status", set(json.loads(sample.payload.to_bytes())))

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


@pytest.fixture(scope="module")
def published(tmp_path_factory):
    from host.recorder import Recorder

    tmp = tmp_path_factory.mktemp("protocol")
    port = free_port()
    rig = sim_rig_toml(tmp, port, rig="doc", views=2, width=96, height=64, status_period_s=0.2, extra=EXTRA)
    agent = spawn(["-m", "agent", "run", "--config", str(rig)], tmp / "agent.log")
    seen = Collector(port)
    session = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"], False))
    recorder = Recorder(tmp / "runs", session, rig="doc")
    try:

        def ask(cmd: str, args: dict | None = None) -> zenoh.Reply:
            key, payload = f"phenorig/doc/cmd/{cmd}", json.dumps(args or {}).encode()
            return wait_for(lambda: list(session.get(key, payload=payload, timeout=2)), 30, cmd)[0]

        wait_for(lambda: seen.seen.get("status"), 30, "the agent's status")
        for n, plan in enumerate(("sweep", "pair"), 1):
            ask("start", {"plan": plan})
            wait_for(lambda n=n: seen.ended >= n and len(recorder.completed) >= n, 60, f"{plan} recorded")
        error = ask("move", {"device": "nothing", "angle_deg": 1.0})
        time.sleep(1.2)  # one more status period of each, idle
    finally:
        recorder.close()
        session.close()
        seen.close()
        agent.terminate()
        agent.wait(20)
    return seen, error


def test_every_published_field_is_documented_and_every_documented_one_is_seen(published):
    seen, _ = published
    doc = documented(DOC.read_text())
    missing_sections = sorted(k for k in seen.seen if k not in doc)
    assert not missing_sections, f"docs/protocol.md has no field table for {missing_sections}"
    undocumented = {k: sorted(v - set(doc[k])) for k, v in seen.seen.items() if v - set(doc[k])}
    assert not undocumented, f"published but not in docs/protocol.md: {undocumented}"
    unseen = {
        k: sorted(n for n, always in fields.items() if always and n not in seen.seen.get(k, set()))
        for k, fields in doc.items()
        if k in seen.seen
    }
    assert not any(unseen.values()), f"documented as always present but never published: {unseen}"


def test_the_documented_stream_layouts_and_error_replies_hold(published):
    seen, error = published
    stereo = [m for m in seen.frames if m["camera"] == "stereo"]
    assert {m["stream"] for m in stereo} == {"left", "right"}
    assert all(m["channels"] == 3 and m["channel_order"] == "rgb" for m in stereo)  # colour eyes
    assert all("right_world_to_cam" in m["camera_pose"] for m in stereo)
    assert error.ok is None and error.err is not None  # an error arrives as reply.err
    body = json.loads(error.err.payload.to_bytes())
    assert body["ok"] is False and body["error"] == "CommandError" and "nothing" in body["message"]


def test_the_docs_checksum_code_matches_the_agents(published):
    from agent.codec import checksum

    code = re.search(r"```python\n(# CRC-32C.*?)```", DOC.read_text(), re.S).group(1)
    namespace: dict = {}
    exec(compile(code, str(DOC), "exec"), namespace)
    for data in (b"", b"123456789", bytes(range(256)) * 7):
        assert namespace["crc32c_hex"](data) == checksum(data)
    assert namespace["crc32c_hex"](b"123456789") == "e3069283"  # the CRC-32C check value
