"""Every stream type and rig pose survives MCAP out and back, and shows in Rerun."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from host.bags import import_bag
from host.export.mcap_out import export_mcap
from host.export.rerun_out import export_rerun
from host.runs import load_run
from tests.ecosystem.runs import mixed_run


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    root = tmp_path_factory.mktemp("mixed")
    run = mixed_run(root / "runs")
    summary = export_mcap(run, root / "mixed.mcap")
    return run, root, summary


def test_colour_depth_thermal_and_poses_come_back(mixed):
    run_dir, root, summary = mixed
    assert summary["topics"]["/joint_states"] == 3 and summary["topics"]["/tf"] == 3  # one per step
    assert summary["topics"]["/phenorig/events"] == 5  # started, three steps, completed
    back = load_run(import_bag(root / "mixed.mcap", root / "back")["run"])
    original = load_run(run_dir)
    assert back.manifest["received_frames"] == 9 and len(back.manifest["steps"]) == 3
    for a, b in zip(original.frames_of(), back.frames_of(), strict=True):
        assert (a["step"], a["stream"]) == (b["step"], b["stream"])
        ia, ib = original.image(a), back.image(b)
        assert ia.dtype == ib.dtype and np.array_equal(ia, ib)
        for key, value in a["pose"].items():  # from /joint_states (rad, m), back in degrees and mm
            assert b["pose"][key] == pytest.approx(value, abs=1e-6)
        assert b["intrinsics"]["dist"] == a["intrinsics"]["dist"] and b["intrinsics"]["fy"] == 41.0
        assert np.allclose(b["camera_pose"]["world_to_cam"], a["camera_pose"]["world_to_cam"], atol=1e-9)
        assert b["units"] == a["units"]


def test_poses_come_from_the_bag_not_the_sidecar(mixed, tmp_path):
    """Without PhenoRig's own metadata topics the joint states alone give the rig pose."""
    from host.bags.mapping import BagMapping

    _run_dir, root, _ = mixed
    filtered = tmp_path / "plain.mcap"
    _drop_topics(root / "mixed.mcap", filtered, {"/phenorig/frames", "/phenorig/manifest"})
    back = load_run(import_bag(filtered, tmp_path / "runs", BagMapping())["run"])
    assert back.manifest["plan"]["kind"] == "imported" and back.manifest["rig"] == "imported"
    angles = [f["pose"]["turntable_deg"] for f in back.frames_of("color")]
    assert angles == pytest.approx([0.0, 30.0, 60.0])
    assert [f["pose"]["x_mm"] for f in back.frames_of("thermal")] == pytest.approx([0.0, 10.0, 20.0])
    assert "ground_truth" not in back.frames[0]


def _drop_topics(source, target, drop):
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(source, "rb") as fin, open(target, "wb") as fout:
        reader = make_reader(fin)
        writer = Writer(fout)
        writer.start(profile="ros2", library="test")
        schemas, channels = {}, {}
        for schema, channel, message in reader.iter_messages():
            if channel.topic in drop:
                continue
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id]
                )
            writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time)
        writer.finish()


def test_rerun_shows_depth_thermal_and_the_turning_table(mixed, tmp_path):
    from rerun.chunk import RrdReader

    run_dir, _root, _ = mixed
    export_rerun(run_dir, tmp_path / "mixed.rrd")
    columns: dict[str, set] = {}
    rows: dict[str, int] = {}
    for chunk in RrdReader(tmp_path / "mixed.rrd").store().stream():
        columns.setdefault(chunk.entity_path, set()).update(chunk.to_record_batch().schema.names)
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    assert "DepthImage:meter" in columns["/world/cam0/depth/image"]
    assert any(c.startswith("Image:") for c in columns["/world/cam0/thermal/image"])
    assert "Transform3D:rotation_axis_angle" in columns["/world/turntable"]
    assert rows["/world/turntable"] == 3 and rows["/world/cam0/color/image"] == 3


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_a_run_streams_to_a_running_rerun_viewer(mixed, tmp_path):
    """``export --rerun-connect``: the rerun CLI (shipped with rerun-sdk) stands in for the viewer and
    saves what it receives."""
    import shutil
    import signal
    import subprocess

    from rerun.chunk import RrdReader

    from host.__main__ import main as host_main
    from tests.support import free_port, wait_for

    run_dir, _root, _ = mixed
    port, saved = free_port(), tmp_path / "received.rrd"
    rerun_cli = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    log = open(tmp_path / "rerun.log", "w")  # noqa: SIM115
    viewer = subprocess.Popen([rerun_cli, "--port", str(port), "--save", str(saved)], stdout=log, stderr=log)
    try:
        wait_for(lambda: "Saving incoming" in (tmp_path / "rerun.log").read_text(), 30, "the rerun server")
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        assert host_main(["export", str(run_dir), "--rerun-connect", url]) == 0
        wait_for(lambda: saved.exists() and saved.stat().st_size > 10_000, 30, "the received recording")
    finally:
        viewer.send_signal(signal.SIGINT)
        try:
            viewer.wait(15)
        except subprocess.TimeoutExpired:
            viewer.kill()
            viewer.wait(5)
        log.close()
    # a streamed save has no footer (the viewer never "finishes" it): read it chunk by chunk
    entities = {chunk.entity_path for chunk in RrdReader(saved).stream()}
    assert {"/world/cam0/color/image", "/world/turntable", "/events"} <= entities


def test_no_viewer_is_one_line(mixed, tmp_path):
    from agent.errors import StorageError
    from host.export.rerun_out import send_to_viewer
    from tests.support import free_port

    with pytest.raises(StorageError, match="no Rerun viewer listening at rerun"):
        send_to_viewer(mixed[0], f"rerun+http://127.0.0.1:{free_port()}/proxy")
