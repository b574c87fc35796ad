"""The recorder's completion notes as a door: a good note is read back and queues its run (checked by
content, like the scan); a bad one (not JSON, unknown or wrongly typed fields, a path outside the
root, a run that is not complete) is refused with one log line, once, and changes nothing."""

from __future__ import annotations

import json
import shutil

import pytest
from structlog.testing import capture_logs

from host.catalogue import open_catalogue
from host.facility import Facility, ServeOptions
from host.facility.inbox import INBOX, Inbox, announce
from host.facility.simulate import write_gantry_run
from tests.facility.conftest import SharedClient

T0 = 1_765_000_000 * 10**9
SMALL = {"width": 160, "height": 90, "fx": 125.0}
GOOD = {"rig": "gantry-1", "run_id": "night-1", "path": "gantry-1/night-1", "time_ns": 1, "frames": 3}
BAD_NOTES = {
    "not-json": b"{rig: gantry",
    "unknown-field": json.dumps({**GOOD, "priority": 1}).encode(),
    "bool-frames": json.dumps({**GOOD, "frames": True}).encode(),
    "text-time": json.dumps({**GOOD, "time_ns": "1"}).encode(),
    "negative-frames": json.dumps({**GOOD, "frames": -1}).encode(),
    "escapes-root": json.dumps({**GOOD, "path": "../elsewhere/run"}).encode(),
    "absolute": json.dumps({**GOOD, "path": "/etc/passwd"}).encode(),
    "slash-in-rig": json.dumps({**GOOD, "rig": "a/b"}).encode(),
    "huge": b" " * 5000 + json.dumps(GOOD).encode(),
    "a-list": b"[1, 2]",
}


def _write_bad(folder) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name, data in BAD_NOTES.items():
        (folder / f"0-{name}.json").write_bytes(data)


def test_bad_notes_are_refused_once_each_and_stay(tmp_path):
    root = tmp_path / "runs"
    run = write_gantry_run(root, "gantry-1", "night-1", seed=4, started_ns=T0, plants=["P1"], **SMALL)
    good = announce(root, "gantry-1", "night-1", run, frames=3)
    _write_bad(root / INBOX)
    inbox = Inbox(root)
    with capture_logs() as logs:
        first = inbox.pending()
        again = inbox.pending()
    assert [path for path, _ in first] == [good] == [path for path, _ in again]
    note = first[0][1]
    assert (note.rig, note.run_id, note.path, note.frames) == ("gantry-1", "night-1", "gantry-1/night-1", 3)
    assert inbox.run_dir(note) == run
    refused = [e for e in logs if e["event"] == "completion note refused"]
    assert len(refused) == len(BAD_NOTES)  # one line each, not one per look
    assert all("\n" not in e["error"] and len(e["error"]) < 300 for e in refused)
    assert len(list((root / INBOX).iterdir())) == len(BAD_NOTES) + 1  # nothing deleted or moved


@pytest.mark.slow
def test_serve_queues_a_noted_run_by_its_content_and_refuses_a_false_note(tmp_path, dask_client):
    root = tmp_path / "runs"
    run = write_gantry_run(root, "gantry-1", "night-1", seed=4, started_ns=T0, plants=["P1"], **SMALL)
    unfinished = root / "gantry-2" / "night-2"  # the same frames, still recording (one render is enough)
    shutil.copytree(run, unfinished)
    manifest = json.loads((unfinished / "manifest.json").read_text())
    manifest.update(rig="gantry-2", run_id="night-2", status="recording")
    (unfinished / "manifest.json").write_text(json.dumps(manifest))
    good = announce(root, "gantry-1", "night-1", run, frames=3)
    false = announce(root, "gantry-2", "night-2", unfinished, frames=3)
    wrong = announce(root, "gantry-9", "night-1", run, frames=3)  # names another run than is there
    _write_bad(root / INBOX)
    facility = Facility(ServeOptions(root=root, poll_s=3600.0), client=dask_client)
    try:
        with capture_logs() as logs:
            assert facility.take_notes() == 1
            assert facility.take_notes() == 0
        runs = facility.catalogue.runs()
    finally:
        facility.client = SharedClient(dask_client)
        facility.close()
    assert [(r["rig"], r["run_id"], r["state"]) for r in runs] == [("gantry-1", "night-1", "queued")]
    assert not good.exists() and false.exists() and wrong.exists()  # taken once queued; the rest stay
    refused = [e["error"] for e in logs if e["event"] == "completion note refused"]
    assert len(refused) == len(BAD_NOTES) + 2
    assert any("not complete" in why for why in refused) and any("gantry-9/night-1" in why for why in refused)
    with open_catalogue(f"sqlite:///{root / 'catalogue.sqlite'}") as cat:
        assert len(cat.runs()) == 1
