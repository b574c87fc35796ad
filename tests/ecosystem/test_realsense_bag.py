"""ROS 2 bags with the RealSense ROS driver's topic names import with the default mapping and process;
ROS 1 bags and the image encodings bags carry import too."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from host.__main__ import main as host_main
from host.bags.reader import image_array
from host.cloud import read_ply
from host.runs import load_run
from tests.ecosystem.bags import BASELINE_M, T0, T, ros_image, ros_info, write_realsense_bag

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def pair():
    from host.stems import render_stems_pair

    return render_stems_pair(seed=3)


@pytest.fixture(scope="module")
def realsense(tmp_path_factory, pair):
    root = tmp_path_factory.mktemp("realsense")
    written = write_realsense_bag(root / "d435_run", pair, sets=2, storage="sqlite3")
    assert host_main(["import", str(root / "d435_run"), "--out", str(root / "runs")]) == 0
    return root / "runs" / "imported" / "d435_run", written


def test_realsense_topics_import_with_the_default_mapping(realsense):
    run_dir, written = realsense
    run = load_run(run_dir)
    assert run.manifest["status"] == "complete" and run.manifest["received_frames"] == 8
    assert run.manifest["imported_from"]["unused"] == ["/rosout"]
    assert {(f["camera"], f["stream"]) for f in run.frames} == {
        ("camera", s) for s in ("color", "depth", "left", "right")
    }
    assert [s["index"] for s in run.manifest["steps"]] == [0, 1]
    k = written["intrinsics"]
    for frame in run.frames:
        assert {key: frame["intrinsics"][key] for key in k} == k
    left, right = run.frames_of("left")[0], run.frames_of("right")[0]
    assert left["stereo"] == {"baseline_m": pytest.approx(BASELINE_M), "rectified": True}
    assert np.array_equal(run.image(left), written["left"]) and np.array_equal(
        run.image(right), written["right"]
    )
    depth = run.image(run.frames_of("depth")[0])
    assert depth.dtype == np.uint16 and np.array_equal(depth, written["depth"])
    assert np.array_equal(run.image(run.frames_of("color")[0]), written["colour"])


def test_frame_sets_record_their_skew(realsense):
    run_dir, _ = realsense
    run = load_run(run_dir)
    skews = {f["stream"]: f["sync"]["skew_ns"] for f in run.frames if f["step"] == 0}
    # infra1 at t, colour and depth at t + 1 ms, infra2 at t + 3 ms; reference = the median stamp
    assert skews == {"left": -1_000_000, "color": 0, "depth": 0, "right": 2_000_000}
    assert run.manifest["sync"]["max_skew_ms"] == 2.0 and run.manifest["sync"]["incomplete_sets"] == 0


def test_tf_and_imu_come_along(realsense):
    run_dir, written = realsense
    run = load_run(run_dir)
    left = run.frames_of("left")[0]
    # camera_link -> infra1 optical (REP 103 -> optical axes): the camera looks along camera_link's +x
    world_to_cam = np.asarray(left["camera_pose"]["world_to_cam"])
    assert np.allclose(world_to_cam[:3, :3] @ [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], atol=1e-9)
    colour = run.frames_of("color")[0]
    assert np.allclose(np.asarray(colour["camera_pose"]["world_to_cam"])[:3, 3], [0.015, 0.0, 0.0], atol=1e-9)
    assert "camera_pose" not in run.frames_of("right")[0]  # infra2 is not in this bag's tf tree
    assert not list(run_dir.parents[1].glob(".import-series-*"))  # the staging folder went
    lines = (run_dir / "series" / "camera_imu.jsonl").read_text().splitlines()
    assert len(lines) == written["imu"]
    first = json.loads(lines[0])
    assert first["linear_acceleration_m_s2"] == [0.0, 9.81, 0.05] and first["t_ns"] == T0 - 6_000_000


def test_imported_realsense_run_processes(realsense):
    run_dir, _ = realsense
    done = subprocess.run(
        [sys.executable, "-m", "host", "process", str(run_dir)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
    )
    assert done.returncode == 0, done.stderr[-2000:]
    summary = json.loads(done.stdout)
    assert summary["pipelines"] == ["stereo"] and len(summary["stereo"]["pairs"]) == 2
    cloud = read_ply(run_dir / "products" / "stereo_d435_run_0_raw.ply")
    depth = np.median(cloud.points[:, 2])
    assert 0.25 < depth < 0.8  # the stems scene stands 0.3-0.6 m in front of the rig
    assert summary["stereo"]["pairs"][0]["raw_density"] > 0.3


def test_ros2_bag_in_mcap_storage(tmp_path, pair):
    write_realsense_bag(tmp_path / "bag", pair, sets=1, storage="mcap")
    assert host_main(["import", str(tmp_path / "bag"), "--out", str(tmp_path / "runs")]) == 0
    assert load_run(tmp_path / "runs" / "imported" / "bag").manifest["received_frames"] == 4


def test_ros1_bag_imports(tmp_path):
    """ROS 1 bags (rosbag record on Noetic): the same topics, the ROS 1 wire format."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    image, info = "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo"
    k = {"width": 32, "height": 24, "fx": 30.0, "fy": 30.0, "cx": 15.5, "cy": 11.5}
    grey = (np.arange(32 * 24) % 251).astype(np.uint8).reshape(24, 32)
    with Writer(tmp_path / "old.bag") as writer:
        ci = writer.add_connection("/camera/color/image_raw", image, typestore=store)
        cc = writer.add_connection("/camera/color/camera_info", info, typestore=store)
        for n in range(3):
            t = T0 + n * 100_000_000
            img_msg = _ros1(store, ros_image(t, "camera_color_optical_frame", grey, "mono8"), image, n)
            info_msg = _ros1(store, ros_info(t, "camera_color_optical_frame", k), info, n)
            writer.write(ci, t, store.serialize_ros1(img_msg, image))
            writer.write(cc, t, store.serialize_ros1(info_msg, info))
    assert host_main(["import", str(tmp_path / "old.bag"), "--out", str(tmp_path / "runs")]) == 0
    run = load_run(tmp_path / "runs" / "imported" / "old")
    assert len(run.frames) == 3 and run.frames_of("color")[2]["step"] == 2
    assert np.array_equal(run.image(run.frames_of("color")[0]), grey)
    assert run.frames[0]["intrinsics"]["fx"] == 30.0


def _ros1(store, msg, msgtype, seq):
    """A ROS 2-shaped message as its ROS 1 twin (the header has a sequence number)."""
    header = store.types["std_msgs/msg/Header"](seq=seq, stamp=msg.header.stamp, frame_id=msg.header.frame_id)
    fields = {f: getattr(msg, f) for f in msg.__dataclass_fields__ if f != "header"}
    if msgtype.endswith("CameraInfo"):
        fields = {{"d": "D", "k": "K", "r": "R", "p": "P"}.get(f, f): v for f, v in fields.items()}
    return store.types[msgtype](header=header, **fields)


def _compressed(fmt: str, data: bytes):
    return T["sensor_msgs/msg/CompressedImage"](
        header=ros_image(T0, "f", np.zeros((1, 1), np.uint8), "mono8").header,
        format=fmt,
        data=np.frombuffer(data, np.uint8),
    )


def test_compressed_and_float_encodings_decode():
    rgb = np.zeros((8, 10, 3), np.uint8)
    rgb[..., 0] = 200  # red
    ok, jpeg = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    decoded = image_array(
        _compressed("rgb8; png compressed bgr8", jpeg.tobytes()), "sensor_msgs/msg/CompressedImage", "color"
    )
    assert np.array_equal(decoded, rgb)
    depth = (np.arange(80, dtype=np.uint16) * 10).reshape(8, 10)
    ok, png = cv2.imencode(".png", depth)
    header = b"\x00" * 12  # compressed_depth_image_transport's ConfigHeader before the PNG
    msg = _compressed("16UC1; compressedDepth png", header + png.tobytes())
    assert np.array_equal(image_array(msg, "sensor_msgs/msg/CompressedImage", "depth"), depth)
    metres = np.full((4, 5), 0.4321, np.float32)
    metres[0, 0] = np.nan
    raw = image_array(ros_image(T0, "f", metres, "32FC1"), "sensor_msgs/msg/Image", "depth")
    assert raw.dtype == np.uint16 and raw[0, 0] == 0 and raw[1, 1] == 432
    tenths = np.array([[4000, 0], [65535, 123]], np.uint16)  # 0.1 mm counts (e.g. a D405)
    as_mm = image_array(ros_image(T0, "f", tenths, "16UC1"), "sensor_msgs/msg/Image", "depth", 0.0001)
    assert as_mm.tolist() == [[400, 0], [6554, 12]]
    bgr = image_array(ros_image(T0, "f", rgb[..., ::-1], "bgr8"), "sensor_msgs/msg/Image", "color")
    assert np.array_equal(bgr, rgb)


def test_foxglove_json_mcap_imports(tmp_path):
    """A plain MCAP of Foxglove's own JSON schemas (what the Foxglove SDK writes), no ROS at all."""
    import base64

    from mcap.writer import Writer

    rgb = (np.arange(12 * 16 * 3) % 256).astype(np.uint8).reshape(12, 16, 3)
    with open(tmp_path / "fox.mcap", "wb") as fh:
        writer = Writer(fh)
        writer.start(profile="", library="test")
        ids = {
            name: writer.register_schema(f"foxglove.{name}", "jsonschema", b"{}")
            for name in ("RawImage", "CameraCalibration", "FrameTransform", "Log")
        }
        image = writer.register_channel("/cam/color/image_raw", "json", ids["RawImage"])
        calib = writer.register_channel("/cam/color/camera_info", "json", ids["CameraCalibration"])
        tf = writer.register_channel("/tf", "json", ids["FrameTransform"])
        logs = writer.register_channel("/log", "json", ids["Log"])
        for n in range(2):
            t = T0 + n * 200_000_000
            stamp = {"sec": t // 10**9, "nsec": t % 10**9}
            data = base64.b64encode(rgb.tobytes()).decode()
            msgs = [
                (
                    image,
                    {
                        "timestamp": stamp,
                        "frame_id": "cam",
                        "width": 16,
                        "height": 12,
                        "encoding": "rgb8",
                        "step": 48,
                        "data": data,
                    },
                ),
                (
                    calib,
                    {
                        "timestamp": stamp,
                        "frame_id": "cam",
                        "width": 16,
                        "height": 12,
                        "distortion_model": "plumb_bob",
                        "D": [0, 0, 0, 0, 0],
                        "K": [20, 0, 7.5, 0, 21, 5.5, 0, 0, 1],
                        "R": [1, 0, 0, 0, 1, 0, 0, 0, 1],
                        "P": [20, 0, 7.5, 0, 0, 21, 5.5, 0, 0, 0, 1, 0],
                    },
                ),
                (
                    tf,
                    {
                        "timestamp": stamp,
                        "parent_frame_id": "map",
                        "child_frame_id": "cam",
                        "translation": {"x": 0.1 * n, "y": 0, "z": 1},
                        "rotation": {"x": 0, "y": 0, "z": 0, "w": 1},
                    },
                ),
                (
                    logs,
                    {"timestamp": stamp, "level": 2, "message": "hello", "name": "x", "file": "", "line": 0},
                ),
            ]
            for channel, msg in msgs:
                writer.add_message(channel, t, json.dumps(msg).encode(), t)
        writer.finish()
    assert host_main(["import", str(tmp_path / "fox.mcap"), "--out", str(tmp_path / "runs")]) == 0
    run = load_run(tmp_path / "runs" / "imported" / "fox")
    assert len(run.frames) == 2 and np.array_equal(run.image(run.frames[0]), rgb)
    assert run.frames[0]["intrinsics"]["fy"] == 21.0
    second = np.asarray(run.frames_of("color")[1]["camera_pose"]["world_to_cam"])
    assert np.allclose(second[:3, 3], [-0.1, 0.0, -1.0])  # camera at (0.1, 0, 1) in the map
    assert run.manifest["imported_from"]["unused"] == ["/log"]
