"""A simulated field-stereo run -> MCAP -> import -> process gives the traits of the original run; the
MCAP and Rerun files load back with their own libraries' readers; the plain files open in theirs."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from host.__main__ import main as host_main
from host.cloud import read_ply
from host.runs import load_run
from tests.ecosystem.runs import stems_run


def _rows(path):
    with open(path, newline="") as fh:
        return [{k: v for k, v in row.items() if k != "seconds"} for row in csv.DictReader(fh)]


@pytest.fixture(scope="module")
def trip(tmp_path_factory):
    import trimesh

    root = tmp_path_factory.mktemp("trip")
    original = stems_run(root / "runs", seeds=(0,))
    assert host_main(["process", str(original)]) == 0
    # turntable runs write a coloured mesh; put one among the products so every exporter path runs
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    sphere.visual.vertex_colors = np.tile([30, 160, 40, 255], (len(sphere.vertices), 1))
    sphere.export(original / "products" / "tuber_mesh.ply")
    mcap, rrd, files = root / "run.mcap", root / "run.rrd", root / "files"
    args = ["export", str(original), "--mcap", str(mcap), "--rerun", str(rrd), "--files", str(files)]
    assert host_main(args) == 0
    assert host_main(["import", str(mcap), "--out", str(root / "imported")]) == 0
    imported = root / "imported" / "field" / "stems-run"
    assert host_main(["process", str(imported)]) == 0
    return {"original": original, "imported": imported, "mcap": mcap, "rrd": rrd, "files": files}


@pytest.mark.slow  # the module's trip: two stereo runs processed, exported and imported
def test_round_trip_gives_the_same_traits(trip):
    before = _rows(trip["original"] / "products" / "stems.csv")
    after = _rows(trip["imported"] / "products" / "stems.csv")
    assert len(before) == 5
    assert after == before  # lossless frames and the same geometry: the same stems, to the last digit
    summary = json.loads((trip["imported"] / "products" / "stems.json").read_text())
    assert summary["truth_check"]["matched"] == 5  # the simulator's truth came along too


def test_round_trip_keeps_frames_and_their_geometry(trip):
    a, b = load_run(trip["original"]), load_run(trip["imported"])
    assert b.manifest["status"] == "complete" and b.manifest["plan"]["kind"] == "burst"
    assert b.manifest["sync"]["max_skew_ms"] == 0.0
    for fa, fb in zip(a.frames_of(), b.frames_of(), strict=True):
        assert (fa["camera"], fa["stream"], fa["step"], fa["trigger_id"]) == (
            fb["camera"],
            fb["stream"],
            fb["step"],
            fb["trigger_id"],
        )
        assert np.array_equal(a.image(fa), b.image(fb))
        assert fb["source"]["topic"] == f"/stereo/{fa['stream']}/image_raw"
        for key in ("fx", "fy", "cx", "cy", "width", "height"):
            assert fb["intrinsics"][key] == fa["intrinsics"][key]
        # the baseline was read back from the right camera_info's P[3], not from PhenoRig's metadata
        assert fb["stereo"]["baseline_m"] == pytest.approx(fa["stereo"]["baseline_m"], abs=1e-12)
        assert np.allclose(fb["camera_pose"]["world_to_cam"], fa["camera_pose"]["world_to_cam"], atol=1e-9)
        assert fb["capture_ns"] == fa["capture_ns"]


def test_mcap_loads_with_the_mcap_reader(trip):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(trip["mcap"], "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert reader.get_header().profile == "ros2"
        schemas = {s.name for s in summary.schemas.values()}
        assert {
            "sensor_msgs/msg/Image",
            "sensor_msgs/msg/CameraInfo",
            "sensor_msgs/msg/PointCloud2",
            "sensor_msgs/msg/CompressedImage",
            "visualization_msgs/msg/Marker",
            "tf2_msgs/msg/TFMessage",
            "rcl_interfaces/msg/Log",
            "std_msgs/msg/String",
        } <= schemas
        assert all(s.encoding == "ros2msg" for s in summary.schemas.values())
        topics = {c.id: c.topic for c in summary.channels.values()}
        counts = {topics[i]: n for i, n in summary.statistics.channel_message_counts.items()}
        assert counts["/stereo/left/image_raw"] == counts["/stereo/right/camera_info"] == 1
        assert counts["/phenorig/events"] == 3 and counts["/tf_static"] == 1
        decoded = {}
        for _schema, channel, _message, msg in reader.iter_decoded_messages():
            decoded.setdefault(channel.topic, msg)
    run = load_run(trip["original"])
    left = run.frames_of("left")[0]
    image = decoded["/stereo/left/image_raw"]
    assert image.encoding == "rgb8" and (image.height, image.width) == (720, 1280)
    assert np.array_equal(np.frombuffer(bytes(image.data), np.uint8).reshape(720, 1280, 3), run.image(left))
    right_info = decoded["/stereo/right/camera_info"]
    assert right_info.p[3] == pytest.approx(-right_info.p[0] * 0.038)
    cloud = read_ply(trip["original"] / "products" / "stereo_stems-run_0.ply")
    pc = decoded["/phenorig/cloud/stereo_stems_run_0"]
    assert pc.width == len(cloud.points) and [f.name for f in pc.fields] == ["x", "y", "z", "rgb"]
    assert pc.header.frame_id == "stereo_left_optical_frame"
    marker = decoded["/phenorig/mesh/tuber_mesh"]
    assert marker.type == 11 and len(marker.points) == 3 * 320  # icosphere(2): 320 faces
    traits = json.loads(decoded["/phenorig/traits/stems"].data)
    assert len(traits["rows"]) == 5 and all(r["diameter_m"] > 0.01 for r in traits["rows"])
    assert decoded["/phenorig/events"].level == 20


def test_rrd_loads_with_the_rerun_reader(trip):
    from rerun.chunk import RrdReader

    reader = RrdReader(trip["rrd"])
    assert [r.recording_id for r in reader.recordings()] == ["stems-run"]
    columns: dict[str, set] = {}
    batches: dict[str, list] = {}
    for chunk in reader.store().stream():
        batch = chunk.to_record_batch()
        columns.setdefault(chunk.entity_path, set()).update(batch.schema.names)
        batches.setdefault(chunk.entity_path, []).append(batch)
    assert {"Pinhole:image_from_camera", "Transform3D:mat3x3"} <= columns["/world/stereo/left"]
    assert any(name.startswith("Image:") for name in columns["/world/stereo/left/image"])
    cloud = read_ply(trip["original"] / "products" / "stereo_stems-run_0.ply")
    positions = batches["/world/cloud/stereo_stems_run_0"][0].column("Points3D:positions")
    assert len(positions[0]) == len(cloud.points)
    triangles = batches["/world/turntable/mesh/tuber_mesh"][0].column("Mesh3D:triangle_indices")
    assert len(triangles[0]) == 320
    assert "TextDocument:text" in columns["/traits/stems"]
    assert sum(b.num_rows for b in batches["/events"]) == 3  # started, step 0, completed
    # the stereo cloud went from the left eye into the world: its points sit where the eye looks
    world_to_cam = np.asarray(load_run(trip["original"]).frames_of("left")[0]["camera_pose"]["world_to_cam"])
    world = np.asarray(positions[0].values.flatten().to_numpy(), float).reshape(-1, 3)
    back = world @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    assert np.allclose(back[:1000], cloud.points[:1000], atol=1e-4)


def test_plain_files_open_in_their_tools(trip):
    import open3d as o3d
    import pyarrow.parquet as pq
    import trimesh

    files = trip["files"]
    cloud = read_ply(trip["original"] / "products" / "stereo_stems-run_0.ply")
    opened = o3d.io.read_point_cloud(str(files / "clouds" / "stereo_stems-run_0.ply"))
    assert np.allclose(np.asarray(opened.points), cloud.points, atol=1e-7)
    assert b"property double x" in (files / "clouds" / "stereo_stems-run_0.ply").read_bytes()[:400]
    glb = trimesh.load(files / "meshes" / "tuber_mesh.glb", force="mesh")
    assert len(glb.faces) == 320 and (files / "meshes" / "tuber_mesh.ply").exists()
    table = pq.read_table(files / "traits" / "stems.parquet")
    assert table.num_rows == 5 and str(table.schema.field("diameter_m").type) == "double"
    assert str(table.schema.field("step").type) == "int64"
    cameras = json.loads((files / "cameras.json").read_text())
    assert cameras["format"] == "phenorig.cameras/1"
    assert set(cameras["cameras"]) == {"stereo/left", "stereo/right"} and len(cameras["views"]) == 2
    k = cameras["cameras"]["stereo/left"]
    assert k["K"] == [[k["fx"], 0.0, k["cx"]], [0.0, k["fy"], k["cy"]], [0.0, 0.0, 1.0]]


def test_far_clouds_keep_millimetres(tmp_path):
    """UTM-sized coordinates: float64 in the PLY, an offset named in its header."""
    from host.export.files import write_ply_float64

    points = np.array([[452_123.4567, 5_712_345.6781, 312.0015], [452_124.0, 5_712_346.0, 312.5]])
    path = write_ply_float64(tmp_path / "far.ply", points, np.array([[1, 2, 3], [4, 5, 6]]))
    head = path.read_bytes()[:300].decode("ascii", errors="replace")
    assert "comment offset 452123.728 5712345.839 312.251" in head
    import open3d as o3d

    assert np.allclose(np.asarray(o3d.io.read_point_cloud(str(path)).points), points, atol=1e-6)
