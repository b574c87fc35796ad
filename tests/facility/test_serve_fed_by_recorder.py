"""Serve fed by the recorder, and a plant's identity end to end: a simulated gantry agent whose plan
reads the ArUco label in view, a real recorder over Zenoh that writes the plant id into the manifest
and announces the complete run, and ``host serve`` (polling interval one hour: no scan after the
first) that processes it at once and files the traits under that plant in the catalogue."""

from __future__ import annotations

import json
import threading
import time

import pytest

from agent.bus import Keys, call, open_session
from agent.config import ZenohSection
from agent.errors import BusError
from host.catalogue import open_catalogue
from host.facility import Facility, ServeOptions
from host.facility.inbox import INBOX
from host.recorder import Recorder
from tests.facility.conftest import SharedClient
from tests.support import free_port, spawn, wait_for

pytestmark = pytest.mark.slow

RIG = "gantry-id"


def _rig_toml(folder, port: int, seed: int) -> str:
    return f"""
[rig]
id = "{RIG}"

[zenoh]
listen = ["tcp/127.0.0.1:{port}"]
multicast_scouting = false

[storage]
spool_dir = "{folder / "spool"}"
journal_dir = "{folder / "journal"}"

[logging]
format = "json"

[devices.gantry]
driver = "sim.gantry"
travel_mm = [600.0, 600.0, 300.0]
speed_mm_s = 2000.0
settle_s = 0.0

[devices.stereo]
driver = "sim.stereo"
scene = "canopy"
seed = {seed}
stage = "gantry"
width = 320
height = 180
plant_tag = {{ kind = "aruco", aruco_id = 7 }}

[devices.thermal]
driver = "sim.thermal"
scene = "canopy"
seed = {seed}
stage = "gantry"

[devices.air]
driver = "sim.sensor"
air_temperature_c = 22.0

[plans.raster]
kind = "gantry_raster"
gantry = "gantry"
origin = [0.0, 0.0, 0.0]
spacing = [150.0, 150.0]
counts = [1, 1]
settle_s = 0.0
cameras = ["stereo", "thermal"]
plant_label = "aruco"
plant_ids = {{ "aruco-7" = "tomato-07" }}
"""


def _answers(session) -> bool:
    try:
        return bool(call(session, Keys("phenorig", RIG), "status", {}, timeout=2))
    except BusError:
        return False


def _done(url: str) -> list[dict]:
    with open_catalogue(url) as cat:
        return cat.runs("done")


def _serve(root, client, into: dict) -> None:
    """``host serve`` in a thread of its own (its catalogue connection belongs to that thread)."""
    facility = Facility(ServeOptions(root=root, poll_s=3600.0), client=client)
    into["facility"] = facility
    try:
        facility.serve()
    except Exception as exc:  # noqa: BLE001  (the test reports it)
        into["error"] = repr(exc)
    finally:
        facility.client = SharedClient(client)  # the session's cluster outlives this coordinator
        facility.close()


def test_a_recorded_run_is_processed_at_once_under_the_plant_its_label_names(tmp_path, dask_client):
    out = tmp_path / "runs"
    out.mkdir()
    port = free_port()
    config = tmp_path / "rig.toml"
    config.write_text(_rig_toml(tmp_path, port, seed=23))
    agent = spawn(["-m", "agent", "run", "--config", str(config)], tmp_path / "agent.log")
    session = open_session(
        ZenohSection(mode="peer", connect=[f"tcp/127.0.0.1:{port}"], listen=[], multicast_scouting=False)
    )
    serve: dict = {}
    serving = threading.Thread(target=_serve, args=(out, dask_client, serve), name="serve", daemon=True)
    recorder = None
    try:
        serving.start()
        recorder = Recorder(out, session, prefix="phenorig", rig=RIG)
        wait_for(lambda: _answers(session), 60, "the agent to answer")
        wait_for(lambda: serve.get("facility") and serve["facility"].scans == 1, 60, "serve's first scan")
        call(session, Keys("phenorig", RIG), "start", {"plan": "raster"}, timeout=10)
        (run_dir,) = recorder.wait_complete(1, timeout=90)
        completed = time.monotonic()
        url = f"sqlite:///{out / 'catalogue.sqlite'}"
        (done,) = wait_for(lambda: _done(url), 150, "serve to process the announced run", interval=0.2)
        took = time.monotonic() - completed
    finally:
        if "facility" in serve:
            serve["facility"].stop.set()
        serving.join(30)
        if recorder is not None:
            recorder.close()
        session.close()
        agent.kill()
        agent.wait(10)
    assert "error" not in serve, serve.get("error")
    assert serve["facility"].scans == 1, "the run was found by a scan, not by the recorder's note"
    print(f"\nrun complete -> in the catalogue in {took:.1f} s (one scan, at start, before the run)")
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["plant_id"] == "tomato-07" and "aruco label in stereo/left" in manifest["plant_id_source"]
    assert done["plant_id"] == "tomato-07" and done["run_id"] == manifest["run_id"]
    with open_catalogue(url) as cat:
        rows = cat.traits()
    assert rows and {r["plant_id"] for r in rows} == {"tomato-07"} and {r["rig"] for r in rows} == {RIG}
    assert any(r["trait"] == "canopy_cwsi" for r in rows)
    assert list((out / INBOX).iterdir()) == []  # the note was taken once it was queued
