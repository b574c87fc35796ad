"""A recorder killed inside a frame's write leaves that write's temporary file beside the frames. The run
reopened by the next recorder removes it (the frame was never acknowledged, so the agent re-sends it and
it is stored once), and leaves every other file alone."""

from __future__ import annotations

import numpy as np
from structlog.testing import capture_logs

from host.recorder import RunWriter
from tests.faults.test_recorder_storage import RIG, RUN, frame


def test_a_reopened_run_removes_the_temporary_files_of_writes_a_kill_cut_off(tmp_path):
    rng = np.random.default_rng(5)
    frames = [frame(k, rng) for k in range(4)]
    writer = RunWriter(tmp_path, RIG, RUN)
    for meta, payload in frames[:2]:
        assert writer.store(meta, payload)
    writer.save()
    writer.close()
    folder = writer.path / "frames"
    # what a SIGKILL between atomic_write's open and its rename leaves: the frame's half, the manifest's
    (folder / "00002_cam0_color.png.1a2b3c4d.tmp").write_bytes(frames[2][1][:100])
    (writer.path / "manifest.json.deadbeef.tmp").write_text("{")
    (folder / "notes.tmp").write_text("a user's file")  # not a name atomic_write gives: kept

    with capture_logs() as logs:
        reopened = RunWriter(tmp_path, RIG, RUN)
    try:
        assert sorted(p.name for p in folder.iterdir()) == [
            "00000_cam0_color.png",
            "00001_cam0_color.png",
            "notes.tmp",
        ]
        assert not list(writer.path.glob("*.tmp"))
        warned = [e for e in logs if e["event"].startswith("torn writes removed")]
        assert warned and warned[0]["run_id"] == RUN
        assert warned[0]["files"] == ["00002_cam0_color.png.1a2b3c4d.tmp", "manifest.json.deadbeef.tmp"]
        assert not reopened.store(*frames[1])  # already stored before the kill: a duplicate
        for meta, payload in frames[2:]:  # re-sent by the agent: stored once
            assert reopened.store(meta, payload)
        assert reopened.complete
    finally:
        reopened.close()
    assert (folder / "00002_cam0_color.png").read_bytes() == frames[2][1]
