"""The host conveyor pipeline on the simulated belt (seeds never used for tuning), its plain-file and
recorded-run doors, and its building blocks on exact inputs."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from agent.drivers.sim.conveyor import ConveyorScene
from agent.errors import ReconstructionError, StorageError
from host.conveyor import ConveyorRun, process_folder
from host.conveyor.belt import fit_belt
from host.conveyor.frames import Intrinsics, RGBDFrame
from host.conveyor.measure import completed_volume
from host.conveyor.pipeline import flying_pixels
from host.conveyor.segment import split_touching
from host.conveyor.simstream import attach_truth, belt_stream

SEED = 2024  # not a tuning seed


@pytest.fixture(scope="module")
def belt():
    scene = ConveyorScene(SEED, n_tubers=4, touching_fraction=0.5, pin_fraction=0.5)
    frames = list(belt_stream(scene, width=424, height=240))
    return scene, frames


def _run(frames):
    run = ConveyorRun()
    for f in frames:
        run.add(f)
    result = run.finish()
    attach_truth({f.index: f.meta for f in frames}, result.tubers, result.belt)
    return result


def test_every_tuber_counted_once_and_measured(belt):
    scene, frames = belt
    result = _run(frames)
    ids = [t.truth["id"] for t in result.tubers if t.truth]
    assert sorted(ids) == list(range(4)) and len(result.tubers) == 4
    assert result.speed_mps == pytest.approx(0.8, rel=0.03)  # estimated from the stream, not told
    assert result.trustworthy
    for t in result.tubers:
        truth_ml = t.truth["volume_m3"] * 1e6
        assert t.traits["volume_ml"] == pytest.approx(truth_ml, rel=0.15)
        assert t.traits["visible_height_mm"] == pytest.approx(t.truth["height_m"] * 1000, abs=3)
        assert t.traits["length_mm"] == pytest.approx(t.truth["axis_lengths_m"][0] * 1000, rel=0.12)
        assert set(t.quality) >= {"views", "top_coverage", "completion_vs_ellipsoid", "height"}


def test_plain_folder_door_and_products(belt, tmp_path):
    scene, frames = belt
    (tmp_path / "color").mkdir()
    (tmp_path / "depth").mkdir()
    for f in frames:
        cv2.imwrite(str(tmp_path / "color" / f"{f.index:05d}.png"), cv2.cvtColor(f.color, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(tmp_path / "depth" / f"{f.index:05d}.png"), f.depth_mm)
    k = f.intrinsics
    (tmp_path / "intrinsic.json").write_text(
        json.dumps(
            {  # Open3D layout, as the RealSense tools write
                "width": k.width,
                "height": k.height,
                "intrinsic_matrix": [k.fx, 0, 0, 0, k.fy, 0, k.cx, k.cy, 1],
                "depth_scale": 1000.0,
            }
        )
    )
    summary = process_folder(tmp_path)
    out = tmp_path / "products" / "conveyor"
    assert summary["tuber_count"] == 4 and summary["belt"]["speed_mps"] == pytest.approx(0.8, rel=0.03)
    rows = (out / "tubers.csv").read_text().splitlines()
    assert len(rows) == 5 and rows[0].startswith("tuber,track_id,trustworthy,length_mm")
    assert len(list(out.glob("tuber_*.ply"))) == 4 and (out / "conveyor.png").stat().st_size > 1000
    assert json.loads((out / "conveyor.json").read_text())["quality"]["belt_plane_rms_mm"]["ok"]


def test_plain_folder_refuses_bad_input(tmp_path, capsys):
    from host.__main__ import main

    (tmp_path / "color").mkdir()
    assert main(["conveyor", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "error: conveyor: " in err and "no depth/ folder" in err and "Traceback" not in err
    assert main(["conveyor", str(tmp_path), "--fps", "nan"]) == 2
    assert "fps" in capsys.readouterr().err
    with pytest.raises(ReconstructionError, match="finite"):
        Intrinsics.from_dict(
            {"width": 640, "height": 360, "fx": float("nan"), "fy": 1.0, "cx": 1.0, "cy": 1.0}
        )
    with pytest.raises(StorageError):
        process_folder(tmp_path / "missing")


def test_recorded_run_is_processed_by_host_process(belt, tmp_path):
    from host.process import process_run

    scene, frames = belt
    run = tmp_path / "conveyor-rgbd" / "r1"
    (run / "frames").mkdir(parents=True)
    lines = []
    for f in frames:
        for stream, image in (("color", cv2.cvtColor(f.color, cv2.COLOR_RGB2BGR)), ("depth", f.depth_mm)):
            name = f"frames/{f.index:05d}_{stream}.png"
            cv2.imwrite(str(run / name), image)
            meta = {
                "rig": "conveyor-rgbd",
                "camera": "depth",
                "stream": stream,
                "step": f.index,
                "file": name,
                "trigger_id": f"r1:{f.index}",
                "capture_ns": int(1e18 + f.t_s * 1e9),
                "intrinsics": f.intrinsics.__dict__,
            }
            if stream == "color":
                meta.update(ground_truth=f.meta["ground_truth"], camera_pose=f.meta["camera_pose"])
            lines.append(json.dumps(meta))
    (run / "frames.jsonl").write_text("\n".join(lines))
    (run / "manifest.json").write_text(json.dumps({"status": "complete", "plan": {"kind": "stream"}}))
    summary = process_run(run)
    assert summary["pipelines"] == ["conveyor"] and summary["conveyor"]["tuber_count"] == 4
    assert all(t["truth_id"] is not None for t in summary["conveyor"]["tubers"])


def test_frames_out_of_order_or_mismatched_are_refused():
    k = Intrinsics(64, 36, 50.0, 50.0, 32.0, 18.0)
    run = ConveyorRun()
    good = RGBDFrame(0, 0.0, np.zeros((36, 64, 3), np.uint8), np.full((36, 64), 300, np.uint16), k)
    run.add(good)
    with pytest.raises(ReconstructionError, match="does not advance"):
        run.add(RGBDFrame(1, 0.0, good.color, good.depth_mm, k))
    with pytest.raises(ReconstructionError, match="does not match"):
        run.add(RGBDFrame(2, 0.1, np.zeros((10, 10, 3), np.uint8), good.depth_mm, k))


def test_belt_plane_tilted_camera():
    k = Intrinsics(320, 180, 200.0, 200.0, 160.0, 90.0)
    xs, ys = k.rays()
    n = np.array([0.05, -0.03, -1.0])
    n /= np.linalg.norm(n)
    # plane n.p + 0.3 = 0 seen along each ray: z = -0.3 / (n . ray)
    z = -0.3 / (n[0] * xs[None, :] + n[1] * ys[:, None] + n[2])
    depth = np.rint(z * 1000).astype(np.uint16)
    frame = RGBDFrame(0, 0.0, np.zeros((180, 320, 3), np.uint8), depth, k)
    plane = fit_belt([frame])
    assert np.degrees(np.arccos(abs(plane.normal @ n))) < 0.3 and plane.d == pytest.approx(0.3, abs=0.002)
    assert np.nanmax(np.abs(plane.height_map(depth, k))) < 0.002


def test_touching_domes_split_and_a_bumpy_one_does_not():
    yy, xx = np.mgrid[0:120, 0:200].astype(np.float32)

    def dome(cx, cy, a, b, hgt):
        r = 1 - ((xx - cx) / a) ** 2 - ((yy - cy) / b) ** 2
        return hgt * np.sqrt(np.clip(r, 0, None))

    pair = np.maximum(dome(60, 60, 40, 30, 0.05), dome(139, 60, 40, 30, 0.04))
    parts = split_touching(pair, pair > 0.006, 0.006, 0.002, 0.12, 100, 0.005)
    assert len(parts) == 2 and abs(parts[0].sum() - parts[1].sum()) < 0.25 * parts[0].sum()
    one = dome(100, 60, 60, 35, 0.05) + 0.002 * np.sin(xx / 5) * (dome(100, 60, 60, 35, 1) > 0)  # bumps
    assert len(split_touching(one, one > 0.006, 0.006, 0.002, 0.12, 100, 0.005)) == 1


def test_central_symmetry_completes_a_tilted_ellipsoid():
    from host.conveyor.measure import GRID_M

    a, b, c = 0.045, 0.03, 0.022
    tilt = np.radians(12)
    rot = np.array([[np.cos(tilt), 0, np.sin(tilt)], [0, 1, 0], [-np.sin(tilt), 0, np.cos(tilt)]])
    q = np.linalg.inv(rot @ np.diag([a, b, c]))  # unit-sphere coordinates of a world point
    g = np.arange(-0.06, 0.06, GRID_M) + GRID_M / 2
    x, y = np.meshgrid(g, g, indexing="ij")
    # top of the tilted ellipsoid over each cell: largest z with |q p| = 1
    zs = np.linspace(-0.04, 0.04, 401)
    p = np.stack(
        [
            np.repeat(x[..., None], len(zs), -1),
            np.repeat(y[..., None], len(zs), -1),
            np.broadcast_to(zs, x.shape + zs.shape),
        ],
        -1,
    )
    inside = np.linalg.norm(p @ q.T, axis=-1) <= 1
    top = np.where(inside.any(-1), zs[np.argmax(np.cumsum(inside, -1), -1)], np.nan)
    low = np.nanmin(np.where(inside, zs, np.nan), axis=-1)
    base = np.nanmin(low)
    footprint = np.isfinite(top)
    top = top - base
    vol = completed_volume(top, footprint, float(np.nanmax(top)))
    assert vol == pytest.approx(4 / 3 * np.pi * a * b * c, rel=0.03)


def test_flying_pixels_are_the_depth_jumps():
    depth = np.full((20, 20), 330, np.uint16)
    depth[5:15, 5:15] = 290
    fly = flying_pixels(depth, 6.0)
    assert fly[10, 4] and fly[10, 5] and not fly[10, 10] and not fly[10, 1]


def test_demo_belt_table_prints_measured_next_to_truth(capsys):
    from host.demo import _print_belt

    summary = {
        "folder": "runs/belt",
        "tuber_count": 1,
        "true_count": 1,
        "true_speed_mps": 0.8,
        "frames": 40,
        "seconds": 9.0,
        "belt": {"speed_mps": 0.79},
        "tubers": [
            {
                "tuber": 1,
                "trustworthy": True,
                "length_mm": 80.0,
                "truth_length_mm": 81.0,
                "width_mm": 50.0,
                "truth_width_mm": 51.0,
                "visible_height_mm": 40.0,
                "truth_height_mm": 40.5,
                "volume_ml": 90.0,
                "truth_volume_ml": 92.0,
            }
        ],
    }
    _print_belt(summary)
    out = capsys.readouterr().out
    assert "1 tubers counted (truth 1)" in out and "90.0 /    92.0" in out


def test_normal_averaging_converges_on_the_surface():
    """Twenty noisy views of an ellipsoid cap, merged on a 1 mm grid (0.7 mm RMS off the surface): two
    over-relaxed re-centrings bring the points to within 0.15 mm RMS of the true surface."""
    from host.conveyor.measure import surface_mean

    rng = np.random.default_rng(3)
    a, b, c = 0.04, 0.03, 0.022
    u, v = rng.uniform(0, 2 * np.pi, 60000), np.arccos(rng.uniform(0.2, 1, 60000))
    raw = np.stack([a * np.sin(v) * np.cos(u), b * np.sin(v) * np.sin(u), c * np.cos(v)], 1)
    raw += rng.normal(0, 0.0006, raw.shape) * np.array([0.3, 0.3, 1.0])
    cells = np.floor(raw / 0.001).astype(np.int64)
    _, inverse = np.unique(cells, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    points = np.stack([np.bincount(inverse, raw[:, i]) for i in range(3)], 1) / np.bincount(inverse)[:, None]

    def rms_off(p):
        r = np.sqrt((p[:, 0] / a) ** 2 + (p[:, 1] / b) ** 2 + (p[:, 2] / c) ** 2)
        return float(np.sqrt(np.mean(np.linalg.norm(p - p / r[:, None], axis=1) ** 2)))

    inner = np.linalg.norm(points[:, :2], axis=1) < 0.02  # away from the cut rim
    before, after = rms_off(points[inner]), rms_off(surface_mean(points, raw)[inner])
    assert before > 0.0004 and after < 0.4 * before
