"""The mapping pipeline on a short simulated row, through its plain-folder door (``python -m host mapping``):
trajectory against the simulator's truth, plants and fruit against the row's truth, every product readable;
bad folders refused with one line; lost tracking flagged; runs of the greenhouse go to this pipeline."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from agent.drivers.sim.greenhouse import GreenhouseScene
from host.__main__ import main
from host.mapping.frames import greenhouse_stream
from host.mapping.odometry import Tracker
from host.mapping.pipeline import MappingOptions, _checks
from host.process import run_kind

FPS = 8.0


@pytest.fixture(scope="module")
def row(tmp_path_factory):
    """A 0.5 m row looped round at 0.8 m/s (8.7 m), 320x240 at 8 fps, written as a plain folder."""
    scene = GreenhouseScene(7, row_length_m=0.5, speed_mps=0.8)
    frames = list(greenhouse_stream(scene, FPS, 320, 240))
    folder = tmp_path_factory.mktemp("row")
    (folder / "color").mkdir()
    (folder / "depth").mkdir()
    imu = []
    for f in frames:
        cv2.imwrite(str(folder / "color" / f"{f.index:05d}.png"), cv2.cvtColor(f.color, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(folder / "depth" / f"{f.index:05d}.png"), f.depth_mm)
        imu += [[s["t_s"], *s["accel_mps2"], *s["gyro_rps"]] for s in f.meta["imu"]]
    i = frames[0].intrinsics
    (folder / "intrinsic.json").write_text(
        json.dumps({"width": i.width, "height": i.height, "fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy})
    )
    (folder / "timestamps.txt").write_text("".join(f"{f.t_s:.6f}\n" for f in frames))
    (folder / "imu.csv").write_text(
        "t_s,ax,ay,az,gx,gy,gz\n" + "".join(",".join(f"{v:.7f}" for v in r) + "\n" for r in imu)
    )
    return scene, frames, folder


@pytest.fixture(scope="module")
def mapped(row):
    scene, frames, folder = row
    out = folder / "products"
    assert main(["mapping", str(folder), "--out", str(out), "--voxel-m", "0.006"]) == 0
    return json.loads((out / "summary.json").read_text()), out


def _umeyama_rmse(est: np.ndarray, ref: np.ndarray) -> float:
    me, mr = est.mean(0), ref.mean(0)
    u, _s, vt = np.linalg.svd((ref - mr).T @ (est - me))
    d = np.diag([1, 1, np.sign(np.linalg.det(u @ vt))])
    r = u @ d @ vt
    return float(np.sqrt(np.mean(np.sum((est @ r.T + (mr - r @ me) - ref) ** 2, axis=1))))


def test_trajectory_follows_the_vehicle_round_the_loop(row, mapped):
    _scene, frames, _folder = row
    summary, out = mapped
    lines = [ln.split() for ln in (out / "trajectory.tum").read_text().splitlines() if not ln.startswith("#")]
    assert len(lines) == len(frames) and all(len(ln) == 8 for ln in lines)
    est = np.array([[float(v) for v in ln[1:4]] for ln in lines])
    ref = np.array([np.asarray(f.meta["ground_truth"]["cam_to_world"])[:3, 3] for f in frames])
    assert _umeyama_rmse(est, ref) < 0.05
    checks = {c["check"]: c for c in summary["quality"]["checks"]}
    assert checks["tracking"]["passed"] and checks["loop_closure_drift"]["passed"]
    assert summary["loop_closure"]["gyro_bias"]["source"] == "standstill"


def test_plants_and_fruit_match_the_row(row, mapped):
    scene, _frames, _folder = row
    summary, out = mapped
    truth = scene.truth()
    plants = summary["plants"]
    assert len(plants) == len(truth["plants"])
    for p, t in zip(sorted(plants, key=lambda p: p["stem_x_m"]), truth["plants"], strict=True):
        assert p["height_m"] == pytest.approx(t["height_m"], rel=0.05)
        assert p["canopy_width_m"] == pytest.approx(t["canopy_width_m"], rel=0.3)
    header = (out / "fruit.csv").read_text().splitlines()[0]
    assert header.startswith("fruit,plant,x_m,y_m,z_m,radius_mm,volume_cm3")
    n_true = len(truth["fruits"])
    # at 320x240 a fruit is ~10 px across: found, but with false fits among the trusses (the 640x480 bench
    # scores count and volume against the truth)
    assert 0.4 * n_true <= summary["fruit_count"] <= 2.5 * n_true
    radii = [float(r.split(",")[5]) for r in (out / "fruit.csv").read_text().splitlines()[1:]]
    # the RANSAC fit keeps to the 23-30 mm prior; the final radius weighs it with the outlines' and may
    # pass a bound by its own error (~0.5-1 mm per fruit here, Open3D's odometry moving it run to run)
    assert all(21.5 <= r <= 31.5 for r in radii), (out / "fruit.csv").read_text()
    assert 23.0 <= float(np.median(radii)) <= 30.0


def test_products_are_readable(mapped):
    import open3d as o3d
    import pyoctomap

    summary, out = mapped
    assert len(o3d.io.read_point_cloud(str(out / "map.ply")).points) > 10_000
    octo = summary["octomap"]
    assert 0 < octo["memory_ratio_to_dense"] < 1 and octo["memory_ratio_to_raw_keyframes"] < 0.2
    assert summary["files"].get("octomap_bt")
    tree = pyoctomap.OcTree(0.01)
    assert tree.readBinary(summary["files"]["octomap_bt"]) and tree.getNumLeafNodes() > 1000
    picture = cv2.imread(str(out / "row.png"))
    assert picture is not None and picture.shape[1] > 80  # the 0.5 m row at 5 mm/px, floor cut off
    assert summary["speed"]["realtime_ratio"] > 0 and summary["timing_s"]["odometry"] > 0


@pytest.mark.parametrize(
    "bad",
    [
        ("timestamps.txt", "0.0\nnan\n"),
        ("timestamps.txt", "0.0\n0.0\n"),
        ("timestamps.txt", "0.0\n"),
        ("imu.csv", "t,ax\n0.1,1,2,3,4,5\n"),
        ("imu.csv", "0.1,1,2,3,4,5,inf\n"),
        ("imu.csv", "0.2,0,0,9.8,0,0,0\n0.1,0,0,9.8,0,0,0\n"),
    ],
)
def test_a_bad_folder_is_refused_with_one_line(row, tmp_path, capsys, bad):
    _scene, _frames, folder = row
    small = tmp_path / "small"
    for sub in ("color", "depth"):
        (small / sub).mkdir(parents=True)
        for name in ("00000.png", "00001.png"):
            shutil.copy(folder / sub / name, small / sub / name)
    shutil.copy(folder / "intrinsic.json", small / "intrinsic.json")
    (small / bad[0]).write_text(bad[1])
    assert main(["mapping", str(small)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: mapping: ") and bad[0] in err[0]
    assert not (small / "products").exists()


def test_lost_tracking_is_flagged(row):
    _scene, frames, _folder = row
    tracker = Tracker(frames[0])
    for f in frames[:40]:
        if 28 <= f.index < 34:  # the camera sees nothing for 0.75 s (a lens cap, a cable fault)
            f = type(f)(
                f.index, f.t_s, np.zeros_like(f.color), np.zeros_like(f.depth_mm), f.intrinsics, f.meta
            )
        tracker.track(f)
    assert tracker.traj.lost >= 5
    checks = _checks(tracker.traj, 40, {}, MappingOptions(), 3.0)
    assert not checks[0]["passed"] and checks[0]["lost_frames"] == tracker.traj.lost


def test_greenhouse_runs_go_to_the_mapping_pipeline():
    assert run_kind({"color", "depth"}, set(), {"greenhouse"}) == ["mapping"]
    assert run_kind({"color", "depth"}, set(), set(), None, {"ugv"}) == ["mapping"]
    assert run_kind({"color", "depth"}, set(), {"conveyor"}) == ["conveyor"]


def test_fruit_scoring_takes_out_the_local_map_offset_but_not_false_fits():
    from host.mapping.evaluate import score_fruit
    from host.mapping.fruit import Fruit

    rng = np.random.default_rng(0)
    true = [
        {"id": i, "centre_m": [0.3 * i, 0.0, 0.3 + 0.01 * (i % 3)], "radius_m": 0.026, "volume_m3": 7.36e-5}
        for i in range(12)
    ]
    offset = np.array([0.035, -0.02, 0.01])  # the map's local error there, beyond the 2 cm gate
    found = [Fruit(np.add(t["centre_m"], offset + rng.normal(0, 0.002, 3)), 0.026, 200, 0.0015, 0.7, [0, 0, 0])
             for t in true[:10]]  # fmt: skip
    found.append(Fruit(np.array([1.05, 0.2, 0.9]), 0.025, 200, 0.0015, 0.7, [0, 0, 0]))  # not a fruit
    score = score_fruit(found, np.eye(4), {"fruits": true}, {t["id"] for t in true})
    assert score["fruit_matched"] == 10 and score["fruit_false"] == 1 and score["fruit_missed_visible"] == 2
