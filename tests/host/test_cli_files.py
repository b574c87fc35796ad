"""The plain-file entry points end to end: turntable folder, thermal triple, clouds from other scanners,
and the inputs behind them (angles, masks, intrinsics, schemas)."""

from __future__ import annotations

import json
import random
import shutil

import cv2
import numpy as np
import pytest

from agent.errors import ReconstructionError, StorageError
from host.__main__ import main
from host.cloud import read_ply, write_ply
from host.files.cloud_io import read_cloud
from host.files.cloud_traits import leaf_area
from host.files.inputs import angles_from_step, find_masks, read_angles, read_intrinsics
from host.files.schemas import kinds, load_json, validate

UTM = np.array([512345.678, 5401234.567, 312.25])  # a georeferenced origin (UTM metres)


def _summary(out: str) -> dict:
    return json.loads(out[out.index("{") :])


# -------------------------------------------------------------------------------------- cloud traits


def _plant_cloud(seed: int = 0) -> tuple[np.ndarray, np.ndarray, dict]:
    """A stem (cylinder) and two flat rectangular leaves with known area, around a UTM origin."""
    rng = np.random.default_rng(seed)
    t, z = rng.uniform(0, 2 * np.pi, 3000), rng.uniform(0, 0.30, 3000)
    stem = np.c_[0.004 * np.cos(t), 0.004 * np.sin(t), z]
    leaf1 = np.c_[rng.uniform(0.005, 0.055, 5000), rng.uniform(-0.02, 0.02, 5000), np.full(5000, 0.20)]
    # the second leaf is tilted 30 degrees: its area is that of the tilted rectangle
    u, v = rng.uniform(0, 0.04, 5000), rng.uniform(-0.015, 0.015, 5000)
    leaf2 = np.c_[-0.005 - u * np.cos(np.radians(30)), v, 0.25 + u * np.sin(np.radians(30))]
    points = np.r_[stem, leaf1, leaf2] + UTM
    labels = np.r_[np.zeros(3000), np.ones(5000), np.full(5000, 2.0)]
    truth = {
        "height_m": float(points[:, 2].max() - points[:, 2].min()),
        "leaf_area_m2": 0.05 * 0.04 + 0.04 * 0.03,
        "width_x_m": float(np.ptp(points[:, 0])),
    }
    return points, labels, truth


def _write_pcd(path, points, labels, binary: bool) -> None:
    header = (
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z label\nSIZE 8 8 8 4\nTYPE F F F U\nCOUNT 1 1 1 1\n"
        f"WIDTH {len(points)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(points)}\n"
        f"DATA {'binary' if binary else 'ascii'}\n"
    )
    if binary:
        record = np.empty(len(points), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("label", "<u4")])
        record["x"], record["y"], record["z"], record["label"] = *points.T, labels.astype(np.uint32)
        path.write_bytes(header.encode() + record.tobytes())
    else:
        rows = "".join(
            f"{x:.4f} {y:.4f} {z:.4f} {int(k)}\n" for (x, y, z), k in zip(points, labels, strict=True)
        )
        path.write_text(header + rows)


@pytest.mark.parametrize("fmt", ["ply", "pcd-ascii", "pcd-binary", "xyz"])
def test_cloud_traits_of_a_georeferenced_labelled_cloud(tmp_path, capsys, fmt):
    points, labels, truth = _plant_cloud()
    path = tmp_path / f"plant.{fmt.split('-')[0]}"
    if fmt == "ply":
        record = np.empty(len(points), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("leaf", "<i4")])
        record["x"], record["y"], record["z"], record["leaf"] = *points.T, labels
        header = (
            f"ply\nformat binary_little_endian 1.0\nelement vertex {len(points)}\nproperty double x\n"
            "property double y\nproperty double z\nproperty int leaf\nend_header\n"
        )
        path.write_bytes(header.encode() + record.tobytes())
    elif fmt.startswith("pcd"):
        _write_pcd(path, points, labels, binary=fmt.endswith("binary"))
    else:
        np.savetxt(path, np.c_[points, labels], fmt="%.4f", header="x y z label")
    assert main(["cloud-traits", str(path), "--out", str(tmp_path / "out")]) == 0
    summary = _summary(capsys.readouterr().out)
    traits = summary["traits"]
    assert summary["offset"] == pytest.approx(np.floor(points.min(axis=0)).tolist())
    assert traits["height_m"] == pytest.approx(truth["height_m"], abs=2e-4)  # float32 would be ~0.25 m off
    assert traits["width_x_m"] == pytest.approx(truth["width_x_m"], abs=2e-4)
    assert traits["leaf_count"] == 2
    assert traits["leaf_area_m2"] == pytest.approx(truth["leaf_area_m2"], rel=0.05)
    assert traits["convex_hull_volume_m3"] > 0 and 0 < traits["projected_area_m2"] < 0.2 * 0.2
    assert summary["trustworthy"] and summary["quality"] == []
    validate(json.loads((tmp_path / "out" / "cloud_traits.json").read_text()), "cloud_traits", "cloud_traits")
    for name in ("traits.csv", "traits.json", "cloud.png"):
        assert (tmp_path / "out" / name).is_file()


def test_read_ply_keeps_float64_and_write_ply_keeps_big_coordinates(tmp_path):
    points, _, _ = _plant_cloud()
    write_ply(tmp_path / "geo.ply", points)  # coordinates > 1 km: written as double
    back = read_ply(tmp_path / "geo.ply").points
    assert back.dtype == np.float64
    assert np.abs(back - points).max() < 1e-9
    assert np.ptp(back[:, 0]) == pytest.approx(np.ptp(points[:, 0]), abs=1e-9)


def test_cloud_in_millimetres_given_as_metres_is_flagged(tmp_path, capsys):
    points, _, _ = _plant_cloud()
    np.savetxt(tmp_path / "mm.xyz", (points - UTM) * 1000.0 * 60)  # a 18 m "plant"
    assert main(["cloud-traits", str(tmp_path / "mm.xyz"), "--out", str(tmp_path / "o")]) == 0
    summary = _summary(capsys.readouterr().out)
    assert not summary["trustworthy"] and "units" in summary["quality"][0]


def test_clouds_with_nan_points_say_how_many_were_dropped(tmp_path):
    points, labels, _ = _plant_cloud()
    points[:7] = np.nan
    np.savetxt(tmp_path / "nan.xyz", np.c_[points, labels])
    cloud = read_cloud(tmp_path / "nan.xyz")
    assert cloud.dropped_non_finite == 7 and np.isfinite(cloud.points).all()


def test_leaf_area_of_a_curved_and_a_holed_leaf():
    grid = np.mgrid[0:0.04:0.0005, 0:0.04:0.0005].reshape(2, -1).T
    curved = np.c_[grid, 0.01 * np.sin(grid[:, 0] * 50)]
    xs = np.linspace(0, 0.0395, 20001)
    arc = np.trapezoid(np.sqrt(1 + (0.5 * np.cos(50 * xs)) ** 2), xs)
    assert leaf_area(curved) == pytest.approx(arc * 0.0395, rel=0.02)
    holed = grid[np.hypot(grid[:, 0] - 0.02, grid[:, 1] - 0.02) > 0.01]
    hole = np.pi * 0.01**2
    assert leaf_area(np.c_[holed, np.zeros(len(holed))]) == pytest.approx(0.0395**2 - hole, rel=0.03)


def test_pcd_compressed_and_truncated_are_refused(tmp_path):
    points, labels, _ = _plant_cloud()
    _write_pcd(tmp_path / "a.pcd", points[:10], labels[:10], binary=True)
    data = (tmp_path / "a.pcd").read_bytes()
    (tmp_path / "c.pcd").write_bytes(data.replace(b"DATA binary", b"DATA binary_compressed"))
    with pytest.raises(StorageError, match="binary_compressed"):
        read_cloud(tmp_path / "c.pcd")
    (tmp_path / "t.pcd").write_bytes(data[:-40])
    with pytest.raises(StorageError, match="truncated"):
        read_cloud(tmp_path / "t.pcd")


# ------------------------------------------------------------------------------------------- inputs


def test_masks_named_like_the_images_are_found_and_missing_ones_named(tmp_path):
    names = ["view_000.png", "view_001.png"]
    for name in names:
        cv2.imwrite(str(tmp_path / name), np.full((8, 8), 255, np.uint8))  # same name, mask folder
    masks = find_masks(tmp_path, names, (8, 8))
    assert set(masks) == set(names)
    (tmp_path / "view_001.png").unlink()
    cv2.imwrite(str(tmp_path / "view_001_mask.png"), np.zeros((8, 8), np.uint8))
    assert set(find_masks(tmp_path, names, (8, 8))) == set(names)
    with pytest.raises(
        ReconstructionError, match=r"view_002.png \(looked for view_002.png, view_002.png.png"
    ):
        find_masks(tmp_path, [*names, "view_002.png"], (8, 8))
    with pytest.raises(ReconstructionError, match="8x8, the images are 16x8"):
        find_masks(tmp_path, names, (8, 16))


def test_angles_from_csv_and_step(tmp_path):
    (tmp_path / "a.csv").write_text("image,angle_deg\nb.png,370\na.png,15.5\n")
    assert read_angles(tmp_path / "a.csv", ["a.png", "b.png"]) == {"a.png": 15.5, "b.png": 10.0}
    with pytest.raises(ReconstructionError, match="no angle for 1 image"):
        read_angles(tmp_path / "a.csv", ["a.png", "b.png", "c.png"])
    (tmp_path / "n.csv").write_text("a.png,nan\n")
    with pytest.raises(ReconstructionError, match="not a finite angle"):
        read_angles(tmp_path / "n.csv", ["a.png"])
    assert angles_from_step(["b", "a", "c"], 10.0, -15.0) == {"a": 10.0, "b": 355.0, "c": 340.0}


def test_intrinsics_from_text_json_and_open3d(shared_data, tmp_path):
    assert read_intrinsics("500,510,320,240", 640, 480)["fy"] == 510
    # a real RealSense D405 camera file (Open3D layout, column-major matrix)
    o3d = (
        shared_data / "realsense_d405_intrinsics" / "data" / "potato_example" / "realsense" / "intrinsic.json"
    )
    values = read_intrinsics(str(o3d), 1280, 720)
    assert values["fx"] == pytest.approx(653.76, abs=0.01) and values["cx"] == pytest.approx(643.48, abs=0.01)
    with pytest.raises(ReconstructionError, match="is for 1280x720 images"):
        read_intrinsics(str(o3d), 640, 480)
    (tmp_path / "k.json").write_text(json.dumps({"fx": 35.0, "fy": 35.0, "cx": 1e4, "cy": 1.0}))
    with pytest.raises(ReconstructionError, match="principal point"):
        read_intrinsics(str(tmp_path / "k.json"), 640, 480)


def test_every_schema_is_valid_json_schema_and_errors_name_the_field(tmp_path):
    from jsonschema import Draft202012Validator

    assert {"stereo_calibration", "rectified_description", "thermal_calibration", "run_manifest"} <= set(
        kinds()
    )
    for kind in kinds():
        Draft202012Validator.check_schema(load_json(f"docs/schemas/{kind}.schema.json"))
    bad = {
        "K": [[1, 0, 0], [0, 1, 0], [0, 0, "1"]],
        "image_size": [160, 120],
        "R": np.eye(3).tolist(),
        "T": [0, 0],
    }
    with pytest.raises(StorageError, match=r"therm: (K\[2\]\[2\]|T): "):
        validate(bad, "thermal_calibration", "therm")
    (tmp_path / "d.json").write_text('{"a": 1, "a": 2}')
    with pytest.raises(StorageError, match="appears twice"):
        load_json(tmp_path / "d.json")


def test_recorded_runs_and_products_match_their_schemas(tmp_path):
    from host.turntable import write_simulated_run

    run = write_simulated_run(tmp_path, "tuber", seed=0, views=3, image_scale=0.1)
    validate(load_json(run / "manifest.json"), "run_manifest", "manifest")
    for number, line in enumerate((run / "frames.jsonl").read_text().splitlines()):
        validate(json.loads(line), "frame_line", f"frames.jsonl line {number + 1}")


# ---------------------------------------------------------------------------------------- turntable


@pytest.mark.slow
def test_turntable_from_a_folder_with_shuffled_names(tmp_path, capsys):
    """A plain folder whose file names are not in angle order: the angles CSV sets the ring order and
    the products are those of ``host process`` (same function, fed from files)."""
    from host.turntable import write_simulated_run

    run = write_simulated_run(tmp_path, "tuber", seed=5, views=16, image_scale=0.4)
    frames = [json.loads(line) for line in (run / "frames.jsonl").read_text().splitlines()]
    folder = tmp_path / "photos"
    folder.mkdir()
    order = list(range(len(frames)))
    random.Random(1).shuffle(order)
    rows = []
    for new, index in enumerate(order):
        frame = frames[index]
        shutil.copy(run / frame["file"], folder / f"IMG_{new:04d}.png")
        rows.append(f"IMG_{new:04d}.png,{frame['pose']['turntable_deg']}")
    (tmp_path / "angles.csv").write_text("image,angle_deg\n" + "\n".join(rows) + "\n")
    intrinsics = {**frames[0]["intrinsics"], "width": frames[0]["width"], "height": frames[0]["height"]}
    (tmp_path / "k.json").write_text(json.dumps(intrinsics))
    (tmp_path / "pose.json").write_text(json.dumps(frames[0]["camera_pose"]))
    argv = ["turntable", str(folder), "--intrinsics", str(tmp_path / "k.json"), "--angles"]
    argv += [str(tmp_path / "angles.csv"), "--camera-pose", str(tmp_path / "pose.json"), "--kind", "tuber"]
    assert main(argv) == 0
    summary = _summary(capsys.readouterr().out)
    truth = frames[0]["ground_truth"]["tuber"]
    assert summary["sfm"]["registered"] == 16
    assert summary["traits"]["volume_m3"] == pytest.approx(truth["volume_m3"], rel=0.03)
    # at 0.4x resolution the hull is ~3 mm loose across the thinnest axis (the pipeline's, not the loader's)
    assert np.allclose(summary["traits"]["axis_lengths_m"], truth["axis_lengths_m"], atol=0.004)
    angles = list(summary["inputs"]["angles_deg"].values())
    assert angles == sorted(angles)  # ring order from the angles, not from IMG_0000...
    assert isinstance(summary["trustworthy"], bool) and summary["trustworthy"] == (not summary["quality"])
    products = folder / "products"
    for name in ("traits.csv", "traits.json", "dense.ply", "dense.png", "sparse.ply", "tuber_mesh.ply"):
        assert (products / name).is_file(), name
    validate(load_json(products / "turntable_summary.json"), "turntable_summary", "turntable_summary")


# ------------------------------------------------------------------------------------------ thermal


@pytest.mark.slow
def test_thermal_fuse_of_a_plain_triple(tmp_path, capsys):
    from agent.drivers.sim.thermal import render_gantry_capture

    capture = render_gantry_capture(0, width=640, height=360, fx=500.0)
    cc, tc = capture["colour_camera"], capture["thermal_camera"]
    cv2.imwrite(str(tmp_path / "left.png"), cv2.cvtColor(capture["left"], cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "right.png"), cv2.cvtColor(capture["right"], cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "thermal.tiff"), capture["thermal"].astype(np.float32))
    mount = capture["thermal_from_left"]
    calibration = {
        "rectified": True,
        "image_size": [cc["width"], cc["height"]],
        "fx": cc["fx"],
        "cx": cc["cx"],
        "cy": cc["cy"],
        "baseline_m": capture["baseline_m"],
        "thermal": {
            "K": [[tc["fx"], 0, tc["cx"]], [0, tc["fy"], tc["cy"]], [0, 0, 1]],
            "dist": [0] * 5,
            "image_size": [tc["width"], tc["height"]],
            "R": mount[:3, :3].tolist(),
            "T": mount[:3, 3].tolist(),
        },
    }
    (tmp_path / "cal.json").write_text(json.dumps(calibration))
    truth = capture["ground_truth"]["canopy"]
    argv = [
        "thermal-fuse",
        str(tmp_path / "left.png"),
        str(tmp_path / "right.png"),
        str(tmp_path / "thermal.tiff"),
    ]
    argv += [
        "--calibration",
        str(tmp_path / "cal.json"),
        "--air-temp",
        str(truth["air_temp_c"]),
        "--out",
        str(tmp_path / "o"),
    ]
    assert main(argv) == 0
    summary = _summary(capsys.readouterr().out)
    assert summary["canopy_cwsi"] == pytest.approx(truth["canopy_cwsi"], abs=0.05)
    assert summary["trustworthy"] == (not summary["quality"])
    assert (tmp_path / "o" / "capture_cwsi.ply").is_file()
    # the same thermal frame in kelvin, or as an 8-bit picture, is refused
    cv2.imwrite(str(tmp_path / "k.tiff"), (capture["thermal"] + 273.15).astype(np.float32))
    cv2.imwrite(str(tmp_path / "p.png"), np.clip(capture["thermal"] * 5, 0, 255).astype(np.uint8))
    for bad, why in (("k.tiff", "kelvin"), ("p.png", "8-bit")):
        argv[3] = str(tmp_path / bad)
        assert main(argv) == 2
        assert why in capsys.readouterr().err
