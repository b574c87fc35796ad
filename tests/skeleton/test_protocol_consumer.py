"""A third-party consumer written only from docs/protocol.md: plain zenoh, no PhenoRig imports in the
consumer code (the agent under test is started as a separate process)."""

from __future__ import annotations

import json
import time

import pytest

from tests.skeleton.helpers import free_port, sim_rig_toml, spawn


@pytest.mark.slow
def test_plain_zenoh_consumer_receives_and_acknowledges_frames(tmp_path):
    import crc32c
    import cv2
    import numpy as np
    import zenoh

    port = free_port()
    rig = sim_rig_toml(tmp_path, port, views=3, rig="doc")
    agent = spawn(["-m", "agent", "run", "--config", str(rig)], tmp_path / "agent.log")
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    try:
        frames_sub = session.declare_subscriber("phenorig/doc/frames/**", zenoh.handlers.FifoChannel(64))
        events_sub = session.declare_subscriber("phenorig/doc/events", zenoh.handlers.FifoChannel(64))
        status_sub = session.declare_subscriber("phenorig/doc/status", zenoh.handlers.RingChannel(4))
        ack = session.declare_publisher("phenorig/doc/ack")
        deadline = time.monotonic() + 30
        started = None
        while started is None and time.monotonic() < deadline:
            for reply in session.get(
                "phenorig/doc/cmd/start", payload=json.dumps({"plan": "sweep"}).encode(), timeout=2
            ):
                if reply.ok is not None:
                    started = json.loads(reply.ok.payload.to_bytes())
            time.sleep(0.2)
        assert started and started["ok"] is True
        run_id = started["result"]["run_id"]

        got = {}
        while len(got) < 3 and time.monotonic() < deadline + 30:
            sample = frames_sub.try_recv()
            if sample is None:
                time.sleep(0.01)
                continue
            meta = json.loads(sample.attachment.to_bytes())
            data = sample.payload.to_bytes()
            assert str(sample.key_expr) == f"phenorig/doc/frames/{meta['camera']}/{meta['stream']}"
            assert str(sample.encoding).startswith(meta["encoding"])
            assert f"{crc32c.crc32c(data):08x}" == meta["checksum"]
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
            assert img.shape == tuple(meta["shape"])
            assert meta["frame_id"] == f"{run_id}:{meta['step']}:{meta['camera']}:{meta['stream']}"
            got[meta["frame_id"]] = meta
            ack.put(json.dumps({"frame_ids": [meta["frame_id"]]}).encode())
        assert sorted(m["step"] for m in got.values()) == [0, 1, 2]

        states = []
        while "completed" not in states and time.monotonic() < deadline + 40:
            sample = events_sub.try_recv()
            if sample is None:
                time.sleep(0.01)
                continue
            event = json.loads(sample.payload.to_bytes())
            if event["type"] == "state":
                states.append(event["to"])
                if event["from"] == "idle":
                    assert event["manifest"]["expected_frames"] == 3
        assert states[-1] == "completed"

        # acknowledged frames leave the board's spool (the status says so)
        end = time.monotonic() + 10
        spool_frames = None
        while time.monotonic() < end:
            sample = status_sub.try_recv()
            if sample is not None:
                spool_frames = json.loads(sample.payload.to_bytes())["spool"]["frames"]
                if spool_frames == 0:
                    break
            time.sleep(0.05)
        assert spool_frames == 0
    finally:
        session.close()
        agent.terminate()
        agent.wait(20)
