"""host serve on a real Dask LocalCluster (2 worker processes): complete runs found by content, each
processed once into the catalogue; a broken run recorded as failed and retried on demand; a worker
SIGKILLed mid-task retried without duplicate rows or half-written products."""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time

import pytest

from host.catalogue import open_catalogue
from host.facility import Facility, ServeOptions, find_complete_runs
from host.facility.simulate import write_gantry_run

T0 = 1_765_000_000 * 10**9
HOUR = 3600 * 10**9
SMALL = {"width": 200, "height": 120, "fx": 160.0}

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def client():
    from distributed import Client

    from host.facility.serve import local_cluster

    cluster = local_cluster(2, logging.ERROR)
    c = Client(cluster, timeout=120)
    yield c
    c.close()
    cluster.close()


def _serve(root, client, **kw) -> dict:
    facility = Facility(ServeOptions(root=root, once=True, poll_s=0.2, timeout_s=240, **kw), client=client)
    try:
        return facility.serve()
    finally:
        facility.client = _NoClose(client)  # the module's cluster outlives this coordinator
        facility.close()


class _NoClose:
    def __init__(self, client):
        self.client = client

    def close(self):
        pass


def _leftovers(root) -> list[str]:
    return [str(p) for p in root.rglob(".facility-*")]


def test_complete_runs_are_processed_once_and_a_broken_one_fails_then_retries(tmp_path, client):
    root = tmp_path / "runs"
    good = [
        write_gantry_run(
            root / "site-a",
            f"gantry-{k}",
            f"night-{k}",
            seed=k,
            started_ns=T0 + k * HOUR,
            plants=[f"P{k}"],
            **SMALL,
        )
        for k in range(1)
    ]
    broken = write_gantry_run(root, "gantry-9", "broken", seed=5, started_ns=T0, plants=["P5"], **SMALL)
    thermal = broken / "frames" / "00000_ir_thermal.tiff"
    thermal_bytes = thermal.read_bytes()
    thermal.write_bytes(b"not a tiff")
    recording = write_gantry_run(
        root, "gantry-9", "still-recording", seed=6, started_ns=T0, plants=["P6"], **SMALL
    )
    manifest = json.loads((recording / "manifest.json").read_text())
    (recording / "manifest.json").write_text(
        json.dumps({**manifest, "status": "recording", "received_frames": 1})
    )
    (root / "notes").mkdir()
    (root / "notes" / "manifest.json").write_text("{not json")

    runs, waiting = find_complete_runs(root)
    assert sorted(r.run_id for r in runs) == ["broken", "night-0"]
    assert any("recording" in why for why in waiting.values()) and any(
        "unreadable" in w for w in waiting.values()
    )

    counts = _serve(root, client)
    assert counts == {"queued": 0, "running": 0, "done": 1, "failed": 1}
    with open_catalogue(f"sqlite:///{root / 'catalogue.sqlite'}") as cat:
        failed = cat.runs("failed")
        assert [r["run_id"] for r in failed] == ["broken"] and "cannot read frame file" in failed[0]["error"]
        assert str(broken / "frames") in failed[0]["error"]  # the run's file, not a staging view's
        cwsi = cat.traits(trait="canopy_cwsi")
        assert [r["plant_id"] for r in cwsi] == ["P0"]
        assert all(0.0 < r["value"] < 1.0 and r["unit"] == "1" for r in cwsi)
        rows_before = cat.traits()
    for run in good:
        summary = json.loads((run / "products" / "facility_summary.json").read_text())
        assert summary["pipelines"] == ["stereo", "thermal"] and str(tmp_path) in summary["run"]
        assert ".facility-" not in (run / "products" / "thermal" / "thermal_summary.json").read_text()
    assert _leftovers(root) == []

    thermal.write_bytes(thermal_bytes)  # the operator fixes the file, then asks for a retry
    assert _serve(root, client) == {"queued": 0, "running": 0, "done": 1, "failed": 1}  # not by itself
    counts = _serve(root, client, retry_failed=True)
    assert counts == {"queued": 0, "running": 0, "done": 2, "failed": 0}
    with open_catalogue(f"sqlite:///{root / 'catalogue.sqlite'}") as cat:
        assert [r for r in cat.traits() if r["run_id"] != "broken"] == rows_before  # the others untouched
        assert {r["run_id"]: r["attempts"] for r in cat.runs()} == {"night-0": 1, "broken": 2}


def _worker_pid_running_a_pipeline(client) -> int | None:
    processing = client.processing()
    pids = client.run(os.getpid)
    for worker, keys in processing.items():
        if any(str(k).startswith("pipeline-") and "thermal" in str(k) for k in keys):
            return pids[worker]
    return None


def test_a_worker_killed_mid_task_is_retried_without_duplicates(tmp_path, client):
    root = tmp_path / "runs"
    for k in range(2):
        write_gantry_run(
            root, f"gantry-{k}", f"day-{k}", seed=10 + k, started_ns=T0 + k * HOUR, plants=[f"Q{k}"], **SMALL
        )
    killed: list[int] = []

    def kill_when_running() -> None:
        end = time.monotonic() + 120
        while time.monotonic() < end and not killed:
            pid = _worker_pid_running_a_pipeline(client)
            if pid is not None and list(root.glob("*/.facility-*-thermal-*")):
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
                return
            time.sleep(0.1)

    killer = threading.Thread(target=kill_when_running, daemon=True)
    killer.start()
    counts = _serve(root, client)
    killer.join(5)
    assert killed, "no worker was caught mid-task"
    assert counts == {"queued": 0, "running": 0, "done": 2, "failed": 0}
    with open_catalogue(f"sqlite:///{root / 'catalogue.sqlite'}") as cat:
        rows = cat.traits()
        keys = [(r["rig"], r["run_id"], r["pipeline"], r["item"], r["trait"]) for r in rows]
        assert len(keys) == len(set(keys)) and {r["run_id"] for r in rows} == {"day-0", "day-1"}
    assert _leftovers(root) == []  # the killed attempt's staging folder is gone, products are whole
    for k in range(2):
        products = root / f"gantry-{k}" / f"day-{k}" / "products"
        assert json.loads((products / "facility_summary.json").read_text())["ok"]
