"""Issue 12, point 2: the host's disk fills up mid-run (a real 8 MB tmpfs the test mounts and fills).
The recorder must not crash or keep its liveliness token: it stops acknowledging, says why on its
status key, the agent stops counting it and keeps the frames in its spool; when space returns it
records again and every frame lands once. With --exit-on-storage-error it exits 4 instead."""

from __future__ import annotations

import json
import threading
import time

import zenoh

from agent.bus import zenoh_config
from tests.faults.harness import fill_filesystem


class HostStatus:
    """The recorders' status samples (``phenorig/_host/<id>/status``)."""

    def __init__(self, port: int):
        self.session = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"], False))
        self.samples: list[dict] = []
        self._lock = threading.Lock()
        self._sub = self.session.declare_subscriber("phenorig/_host/*/status", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.samples.append(json.loads(sample.payload.to_bytes()))

    def last(self) -> dict | None:
        with self._lock:
            return self.samples[-1] if self.samples else None

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def test_host_disk_full_is_a_state_the_recorder_leaves_when_space_returns(scenario):
    s = scenario(("host_disk_full", "device_disconnect"))
    status = HostStatus(s.port)
    try:
        s.run_id = s.watch.call("start", {"plan": "sweep"})["run_id"]
        s.wait(lambda: s.watch.steps_done() >= 2, 60, "two steps")
        ballast = fill_filesystem(s.out)
        unusable = s.wait(
            lambda: (x := status.last()) and x["state"] == "storage_unavailable" and x,
            30,
            "the host to say so",
        )
        assert "ENOSPC" in unusable["reason"] and unusable["out"] == str(s.out)
        assert s.wait(lambda: (s.status() or {}).get("hosts") == 0, 30, "the agent to stop counting it")
        held = s.wait(lambda: ((st := s.status()) or {}).get("spool", {}).get("frames") and st, 30, "spool")
        assert held["spool"]["frames"] >= 1 and s.recorder.poll() is None  # kept on the board, still alive
        ballast.unlink()
        state, safe = s.finish(deadline=time.monotonic() + 90)
        assert state == "completed" and safe
        assert s.wait(lambda: (x := status.last()) and x["state"] == "recording", 10, "recording again")
    finally:
        status.close()
    manifest = json.loads((s.out / "enginetest" / s.run_id / "manifest.json").read_text())
    assert manifest["received_frames"] == manifest["expected_frames"] == s.views
    lines = (s.out / "enginetest" / s.run_id / "frames.jsonl").read_text().splitlines()
    ids = [json.loads(line)["frame_id"] for line in lines]
    assert len(ids) == len(set(ids)) == s.views
    assert not [p for p in (s.out / "enginetest" / s.run_id / "frames").iterdir() if p.suffix == ".tmp"]


def test_exit_on_storage_error_exits_non_zero_with_one_line_and_nothing_acknowledged(scenario):
    s = scenario(("host_disk_full", "device_disconnect"))
    s.recorder.terminate()
    s.recorder.wait(15)
    s.recorder_args = ["--exit-on-storage-error"]
    s.start_recorder()
    s.wait(lambda: (s.status() or {}).get("hosts"), 30, "the strict recorder")
    fill_filesystem(s.out)
    s.run_id = s.watch.call("start", {"plan": "sweep"})["run_id"]
    assert s.recorder.wait(60) == 4
    [line] = [x for x in (s.tmp / "recorder.log").read_text().splitlines() if x.startswith("storage error:")]
    assert "ENOSPC" in line
    spool = s.wait(lambda: (st := s.status()) and st["spool"]["frames"] and st["spool"], 30, "spooled")
    assert spool["frames"] >= 1  # not acknowledged, so still on the board
