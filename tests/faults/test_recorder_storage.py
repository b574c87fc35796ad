"""The recorder in-process on a real tmpfs that fills up (ENOSPC), is then remounted read-only under it
(EROFS: the recorder holds no descriptor open there once it has failed) and is at last writable with
room again: nothing is acknowledged that is not stored, the liveliness token is withdrawn while it
cannot store and declared again after, and the frames re-sent then are stored once."""

from __future__ import annotations

import json
import subprocess
import threading

import numpy as np
import pytest
import zenoh

from agent import codec
from agent.bus import zenoh_config
from host.recorder import Recorder
from tests.faults.harness import FaultSetupError, fill_filesystem, mount_tmpfs, unmount
from tests.support import free_port, wait_for

RIG, RUN = "rostore", "20261217T000000-sweep-abcdef"


def frame(step: int, rng: np.random.Generator) -> tuple[dict, bytes]:
    image = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    payload = codec.encode(image, codec.PNG)
    meta = {
        "frame_id": f"{RUN}:{step}:cam0:color",
        "rig": RIG,
        "run_id": RUN,
        "plan": "sweep",
        "step": step,
        "steps": 4,
        "expected_frames": 4,
        "camera": "cam0",
        "stream": "color",
        "encoding": codec.PNG,
        "dtype": "uint8",
        "shape": [48, 64, 3],
        "checksum": codec.checksum(payload),
    }
    return meta, payload


def remount(path, mode: str) -> None:
    subprocess.run(["mount", "-o", f"remount,{mode}", str(path)], check=True, timeout=10)


def test_a_full_then_read_only_disk_withdraws_the_token_and_nothing_is_acked_until_it_recovers(tmp_path):
    out = tmp_path / "out"
    try:
        mount_tmpfs(out, 4)
    except FaultSetupError as exc:
        pytest.skip(str(exc))
    port = free_port()
    host = zenoh.open(zenoh_config("peer", [f"tcp/127.0.0.1:{port}"], [], False))
    board = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"], False))
    acked: list[str] = []
    lock = threading.Lock()

    def on_ack(sample: zenoh.Sample) -> None:
        with lock:
            acked.extend(json.loads(sample.payload.to_bytes())["frame_ids"])

    ack_sub = board.declare_subscriber(f"phenorig/{RIG}/ack", on_ack)
    pub = board.declare_publisher(
        f"phenorig/{RIG}/frames/cam0/color", congestion_control=zenoh.CongestionControl.BLOCK
    )
    recorder = Recorder(out, host, rig=RIG, storage_retry_s=0.2)
    tokens = lambda: list(board.liveliness().get("phenorig/_host/*", timeout=1))  # noqa: E731
    rng = np.random.default_rng(5)
    frames = [frame(k, rng) for k in range(4)]
    send = lambda k: pub.put(frames[k][1], attachment=json.dumps(frames[k][0]).encode())  # noqa: E731
    try:
        wait_for(tokens, 10, "the recorder's token")
        for k in (0, 1):
            send(k)
        wait_for(lambda: len(acked) == 2, 20, "two acknowledgements")
        ballast = fill_filesystem(out)
        send(2)
        wait_for(lambda: recorder.storage_error, 20, "the recorder to notice")
        assert "ENOSPC" in recorder.storage_error and recorder.status()["state"] == "storage_unavailable"
        wait_for(lambda: not tokens(), 10, "the token to be withdrawn")
        remount(out, "ro")  # possible only because the failed recorder closed its files
        wait_for(lambda: "EROFS" in recorder.storage_error, 20, "the new cause to be reported")
        send(3)
        wait_for(lambda: recorder.frames_refused >= 2, 10, "frames refused")
        assert not tokens() and recorder.status()["reason"] == recorder.storage_error
        assert sorted(acked) == sorted(m["frame_id"] for m, _ in frames[:2])  # nothing else acked
        remount(out, "rw")
        ballast.unlink()
        wait_for(lambda: recorder.storing and tokens(), 20, "recording again, token declared")
        for k in (2, 3, 1):  # the agent re-sends what is unacknowledged (and a duplicate)
            send(k)
        wait_for(lambda: len(set(acked)) == 4, 20, "every frame acknowledged")
        wait_for(lambda: recorder.completed, 10, "the run complete")
    finally:
        recorder.close()
        ack_sub.undeclare()
        board.close()
        host.close()
        subprocess.run(["mount", "-o", "remount,rw", str(out)], capture_output=True, timeout=10)
    lines = (out / RIG / RUN / "frames.jsonl").read_text().splitlines()
    ids = [json.loads(x)["frame_id"] for x in lines]
    assert sorted(ids) == sorted(m["frame_id"] for m, _ in frames)  # each stored exactly once
    manifest = json.loads((out / RIG / RUN / "manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["received_frames"] == 4


@pytest.fixture(autouse=True)
def _unmount(tmp_path):
    yield
    unmount(tmp_path / "out")
