"""The import door refuses bad input with one line and changes nothing; mapping files are strict; frame
sets and default topic names behave as documented."""

from __future__ import annotations

import contextlib
import io
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agent.errors import ConfigError, StorageError
from agent.logs import setup_logging
from host.__main__ import main as host_main
from host.bags import import_bag, load_mapping
from host.bags.importer import ImageRecord, assign_frame_sets
from host.bags.mapping import ImageTopic, default_images
from tests.ecosystem.bags import T0, TS, ros_image, ros_info

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def small_bag(tmp_path):
    """A ROS 2 bag of three 16x12 colour frames with their camera_info."""
    from rosbags.rosbag2 import Writer

    k = {"width": 16, "height": 12, "fx": 20.0, "fy": 20.0, "cx": 7.5, "cy": 5.5}
    path = tmp_path / "small"
    with Writer(path, version=9) as writer:
        ci = writer.add_connection("/cam/color/image_raw", "sensor_msgs/msg/Image", typestore=TS)
        cc = writer.add_connection("/cam/color/camera_info", "sensor_msgs/msg/CameraInfo", typestore=TS)
        for n in range(3):
            t = T0 + n * 100_000_000
            rgb = np.full((12, 16, 3), 40 * n, np.uint8)
            writer.write(ci, t, TS.serialize_cdr(ros_image(t, "cam", rgb, "rgb8"), "sensor_msgs/msg/Image"))
            writer.write(cc, t, TS.serialize_cdr(ros_info(t, "cam", k), "sensor_msgs/msg/CameraInfo"))
    return path


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "host", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
    )


def test_corrupt_and_truncated_bags_end_in_one_line(tmp_path, small_bag):
    db3 = next(small_bag.glob("*.db3"))
    truncated = tmp_path / "truncated"
    truncated.mkdir()
    (truncated / "metadata.yaml").write_bytes((small_bag / "metadata.yaml").read_bytes())
    (truncated / db3.name).write_bytes(db3.read_bytes()[:3000])
    # the real command line once: exit code 2, one line on stderr, no traceback
    done = _cli("import", str(truncated), "--out", str(tmp_path / "out"))
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(truncated) in lines[0], done.stderr
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 64)
    for bag in (garbage, tmp_path / "missing.bag", tmp_path / "notes.txt"):
        if bag.suffix == ".txt":
            bag.write_text("not a bag")
        stderr = io.StringIO()
        with contextlib.redirect_stderr(stderr):
            assert host_main(["import", str(bag), "--out", str(tmp_path / "out")]) == 2
        err = stderr.getvalue().strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and str(bag) in err[0], err
    setup_logging("info", "auto")  # host_main pointed the logs at the StringIO: point them back
    assert not (tmp_path / "out").exists(), "a refused import wrote something"


def test_a_truncated_mcap_file_is_refused(tmp_path, small_bag):
    from rosbags.rosbag2 import StoragePlugin, Writer

    path = tmp_path / "mc"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection("/cam/color/image_raw", "sensor_msgs/msg/Image", typestore=TS)
        rgb = np.zeros((12, 16, 3), np.uint8)
        writer.write(conn, T0, TS.serialize_cdr(ros_image(T0, "cam", rgb, "rgb8"), "sensor_msgs/msg/Image"))
    mcap = next(path.glob("*.mcap"))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    with pytest.raises(StorageError, match="cut.mcap"):
        import_bag(cut, tmp_path / "runs")
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").rglob("manifest.json"))


def test_existing_run_is_not_overwritten(tmp_path, small_bag):
    summary = import_bag(small_bag, tmp_path / "runs")
    manifest = Path(summary["run"]) / "manifest.json"
    before = manifest.read_bytes()
    with pytest.raises(StorageError, match="exists already"):
        import_bag(small_bag, tmp_path / "runs")
    assert not list((tmp_path / "runs").glob(".import-series-*"))
    assert manifest.read_bytes() == before
    assert import_bag(small_bag, tmp_path / "runs", run_id="again")["frames"] == 3


@pytest.mark.parametrize(
    ("text", "why"),
    [
        ("sync_tolerance_s = true", "sync_tolerance_s"),  # no bool -> number
        ('sync_tolerance_s = "0.1"', "sync_tolerance_s"),  # no str -> number
        ("sync_tolerance_s = nan", "sync_tolerance_s"),
        ("sync_tolerance_s = inf", "sync_tolerance_s"),
        ("sync_tolerance_s = -0.01", "sync_tolerance_s"),
        ("sync_tolerence_s = 0.1", "sync_tolerence_s"),  # a typo is not silently ignored
        ('[[images]]\ntopic = "/a/image_raw"\ncamera = "a"\nstream = "colour"', "images.0.stream"),
        ('[[images]]\ntopic = "/a/image_raw"\ncamera = "a b"\nstream = "color"', "images.0.camera"),
        ('[poses]\ngantry_joints = ["x", "y"]', "poses.gantry_joints"),
        ("rig = [", "not TOML"),
    ],
)
def test_mapping_files_are_strict(tmp_path, text, why):
    path = tmp_path / "map.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_mapping(path)
    assert why in str(err.value) and "\n" not in str(err.value)


def test_mapping_names_topics_and_streams(tmp_path, small_bag):
    path = tmp_path / "map.toml"
    path.write_text(
        'rig = "bench"\nplan_kind = "burst"\nsync_tolerance_s = 0.05\n'
        '[[images]]\ntopic = "/cam/color/image_raw"\ncamera = "top"\nstream = "color"\n'
    )
    assert host_main(["import", str(small_bag), "--out", str(tmp_path / "runs"), "--mapping", str(path)]) == 0
    from host.runs import load_run

    run = load_run(tmp_path / "runs" / "bench" / "small")
    assert {f["camera"] for f in run.frames} == {"top"} and run.manifest["plan"]["kind"] == "burst"
    assert run.frames[0]["intrinsics"]["fx"] == 20.0  # the sibling camera_info was found by default
    path.write_text('[[images]]\ntopic = "/not/in/bag"\ncamera = "x"\nstream = "color"\n')
    with pytest.raises(StorageError, match="/not/in/bag is not in the bag"):
        import_bag(small_bag, tmp_path / "runs2", load_mapping(path))


def test_bag_without_mapped_images_names_its_topics(tmp_path):
    from rosbags.rosbag2 import Writer

    with Writer(tmp_path / "imu_only", version=9) as writer:
        writer.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=TS)
    with pytest.raises(
        StorageError, match=r"no image topic matches the mapping; topics: /imu \(sensor_msgs/msg/Imu\)"
    ):
        import_bag(tmp_path / "imu_only", tmp_path / "runs")


def _record(topic, camera, stream, t_ns):
    return ImageRecord(topic, 0, t_ns, "f", ImageTopic(topic=topic, camera=camera, stream=stream))


def test_frame_sets_by_timestamp():
    ms = 1_000_000
    records = [
        _record("/a", "cam", "left", 0),
        _record("/b", "cam", "right", 4 * ms),
        _record("/a", "cam", "left", 100 * ms),
        _record("/b", "cam", "right", 97 * ms),  # stamped before its partner: same set
        _record("/a", "cam", "left", 200 * ms),  # its partner was dropped: a set of one
        _record("/a", "cam", "left", 210 * ms),  # within the tolerance, but the stream is taken
    ]
    sets = assign_frame_sets(records, 20 * ms)
    assert [len(s) for s in sets] == [2, 2, 1, 1]
    assert [r.skew_ns for r in sets[0]] == [0, 4 * ms]
    assert sorted(r.skew_ns for r in sets[1]) == [0, 3 * ms]
    assert [r.step for r in sets[3]] == [3]


def test_default_mapping_of_common_topic_names():
    topics = {
        "/camera/color/image_raw": "sensor_msgs/msg/Image",
        "/camera/color/image_raw/compressed": "sensor_msgs/msg/CompressedImage",
        "/camera/depth/image_rect_raw": "sensor_msgs/msg/Image",
        "/camera/aligned_depth_to_color/image_raw": "sensor_msgs/msg/Image",
        "/camera/infra1/image_rect_raw": "sensor_msgs/msg/Image",
        "/camera/infra2/image_rect_raw": "sensor_msgs/msg/Image",
        "/stereo/left/image_rect_color": "sensor_msgs/msg/Image",
        "/stereo/right/image_rect_color": "sensor_msgs/msg/Image",
        "/flir/thermal/image_raw": "sensor_msgs/msg/Image",
        "/camera/color/camera_info": "sensor_msgs/msg/CameraInfo",
        "/odom": "nav_msgs/msg/Odometry",
    }
    mapped = {(i.topic, i.camera, i.stream) for i in default_images(topics)}
    assert mapped == {
        ("/camera/color/image_raw", "camera", "color"),  # raw wins over its compressed twin
        ("/camera/aligned_depth_to_color/image_raw", "camera", "depth"),  # aligned wins over raw depth
        ("/camera/infra1/image_rect_raw", "camera", "left"),
        ("/camera/infra2/image_rect_raw", "camera", "right"),
        ("/stereo/left/image_rect_color", "stereo", "left"),
        ("/stereo/right/image_rect_color", "stereo", "right"),
        ("/flir/thermal/image_raw", "flir", "thermal"),
    }


def test_export_refuses_a_folder_that_is_not_a_run(tmp_path):
    done = _cli("export", str(tmp_path), "--mcap", str(tmp_path / "x.mcap"))
    assert done.returncode == 2 and done.stderr.strip().count("\n") == 0
    assert "is not a recorded run" in done.stderr and not (tmp_path / "x.mcap").exists()


def test_import_checks_itself_and_draws_its_timing(tmp_path, small_bag):
    from host.runs import load_run

    summary = import_bag(small_bag, tmp_path / "runs")
    run = load_run(summary["run"])
    quality = run.manifest["import_quality"]
    assert quality["trustworthy"] and summary["trustworthy"]
    assert [c["passed"] for c in quality["checks"]] == [True, True]
    import cv2

    picture = cv2.imread(str(run.path / "products" / "import_sync.png"))
    assert picture is not None and picture.shape[1] == 1000


def test_an_image_without_camera_info_is_flagged(tmp_path):
    from rosbags.rosbag2 import Writer

    with Writer(tmp_path / "bare", version=9) as writer:
        conn = writer.add_connection("/cam/color/image_raw", "sensor_msgs/msg/Image", typestore=TS)
        for n in range(2):
            rgb = np.zeros((6, 8, 3), np.uint8)
            writer.write(
                conn,
                T0 + n,
                TS.serialize_cdr(ros_image(T0 + n * 10**8, "c", rgb, "rgb8"), "sensor_msgs/msg/Image"),
            )
    summary = import_bag(tmp_path / "bare", tmp_path / "runs")
    assert not summary["trustworthy"] and summary["without_camera_info"] == ["/cam/color/image_raw"]
    from host.runs import load_run

    reason = load_run(summary["run"]).manifest["import_quality"]["reason"]
    assert reason == "failed: every image topic has a camera_info"


def test_two_topics_for_one_stream_are_refused(tmp_path, small_bag):
    path = tmp_path / "map.toml"
    twice = '[[images]]\ntopic = "/cam/color/image_raw"\ncamera = "c"\nstream = "color"\n'
    path.write_text(twice + twice.replace("/cam/color/image_raw", "/cam/color/camera_info"))
    with pytest.raises(StorageError, match="both map to c/color"):
        import_bag(small_bag, tmp_path / "runs", load_mapping(path))


def test_bad_options_are_one_line(tmp_path, small_bag):
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr):
        assert host_main(["import", str(small_bag), "--out", str(tmp_path / "o"), "--rig", "a b"]) == 2
    setup_logging("info", "auto")  # host_main pointed the logs at the StringIO: point them back
    err = stderr.getvalue().strip().splitlines()
    assert err == ["error: --rig: String should match pattern '^[A-Za-z0-9_\\-]+$'"]
    assert not (tmp_path / "o").exists()
