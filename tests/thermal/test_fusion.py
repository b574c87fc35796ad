"""Thermal-colour fusion and CWSI on simulated gantry captures with known geometry and temperatures."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from agent.drivers.sim.thermal import render_gantry_capture, thermal_from_colour_matrix
from agent.errors import ReconstructionError
from host.thermal import (
    FusionGeometry,
    ThermalConfig,
    cwsi_values,
    find_wet_reference,
    kmeans_filter,
    kmeans_leaf_groups,
    main_thermal,
    process_capture,
    process_thermal_run,
    two_means_1d,
)

# test resolution: half the gantry camera's 1280x720 keeps the suite fast; the bench runs full size
WIDTH, HEIGHT, FX = 640, 360, 500.0
# the calibration used by the pipeline is off from the true mount by this drift (a knocked camera)
DRIFT = thermal_from_colour_matrix((0.002, 0.0, 0.0), (0.25, -0.2, 0.0))


def _geometry(capture: dict, drift: np.ndarray | None = DRIFT) -> FusionGeometry:
    cc, tc = capture["colour_camera"], capture["thermal_camera"]
    stereo = {
        "rectified": True,
        "image_size": [cc["width"], cc["height"]],
        "fx": cc["fx"],
        "cx": cc["cx"],
        "cy": cc["cy"],
        "baseline_m": capture["baseline_m"],
    }
    believed = (
        capture["thermal_from_left"] if drift is None else np.linalg.inv(drift) @ capture["thermal_from_left"]
    )
    thermal = {
        "K": [[tc["fx"], 0, tc["cx"]], [0, tc["fy"], tc["cy"]], [0, 0, 1]],
        "dist": [0] * 5,
        "image_size": [tc["width"], tc["height"]],
        "R": believed[:3, :3].tolist(),
        "T": believed[:3, 3].tolist(),
    }
    return FusionGeometry.from_calibrations(stereo, thermal)


def _true_thermal_px(capture: dict, pixels: np.ndarray) -> np.ndarray:
    """Where the surface seen at each left pixel truly lies in the thermal image (true depth, true mount)."""
    cc, tc = capture["colour_camera"], capture["thermal_camera"]
    rows, cols = pixels[:, 0], pixels[:, 1]
    z = capture["left_depth"][rows, cols]
    xyz = np.stack([(cols - cc["cx"]) / cc["fx"] * z, (rows - cc["cy"]) / cc["fy"] * z, z], axis=1)
    t = capture["thermal_from_left"]
    xt = xyz @ t[:3, :3].T + t[:3, 3]
    return np.stack(
        [tc["fx"] * xt[:, 0] / xt[:, 2] + tc["cx"], tc["fy"] * xt[:, 1] / xt[:, 2] + tc["cy"]], axis=1
    )


def _control_points(capture: dict) -> tuple[np.ndarray, np.ndarray]:
    """Corners of the wet and dry reference plates, projected with the true geometry."""
    truth = capture["ground_truth"]["canopy"]
    half = truth["reference_size_m"][0] / 2
    corners = []
    for centre in (truth["wet_ref_centre_m"], truth["dry_ref_centre_m"]):
        for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
            corners.append([centre[0] + sx * half, centre[1] + sy * half, centre[2]])
    world = np.c_[np.array(corners), np.ones(len(corners))]
    cam = (capture["world_to_left"] @ world.T).T[:, :3]
    cc, tc = capture["colour_camera"], capture["thermal_camera"]
    left = np.stack(
        [cc["fx"] * cam[:, 0] / cam[:, 2] + cc["cx"], cc["fy"] * cam[:, 1] / cam[:, 2] + cc["cy"]], 1
    )
    th = (capture["world_to_thermal"] @ world.T).T[:, :3]
    thermal = np.stack(
        [tc["fx"] * th[:, 0] / th[:, 2] + tc["cx"], tc["fy"] * th[:, 1] / th[:, 2] + tc["cy"]], 1
    )
    inside = (
        (thermal[:, 0] >= 0)
        & (thermal[:, 0] < tc["width"])
        & (thermal[:, 1] >= 0)
        & (thermal[:, 1] < tc["height"])
    )
    return left[inside], thermal[inside]


@pytest.fixture(scope="module")
def capture() -> dict:
    return render_gantry_capture(0, width=WIDTH, height=HEIGHT, fx=FX)


@pytest.fixture(scope="module")
def fused(capture):
    return process_capture(
        capture["left"],
        capture["right"],
        capture["thermal"],
        _geometry(capture),
        capture["ground_truth"]["canopy"]["air_temp_c"],
        ThermalConfig(),
        control_points=_control_points(capture),
    )


def test_registration_error_below_one_pixel_after_refinement(capture, fused):
    truth_px = _true_thermal_px(capture, fused.pixels)
    error = np.linalg.norm(fused.thermal_px - truth_px, axis=1)
    offset = np.array(fused.registration.offset_px)
    unrefined = np.linalg.norm(fused.thermal_px - offset - truth_px, axis=1)
    reg = fused.registration
    print(
        f"\nregistration (thermal px): median {np.median(error):.3f}, mean {error.mean():.3f}, "
        f"p95 {np.percentile(error, 95):.3f}; without the SSIM refinement median {np.median(unrefined):.3f}; "
        f"offset {offset.round(2).tolist()}, SSIM {reg.ssim_unrefined:.3f} -> {reg.ssim:.3f}; "
        f"homography transfer RMS {reg.transfer_rms_px:.3f} left px on {reg.inliers} inliers; "
        f"control-point error (homography, ground-level plates) {reg.control_point_error_px:.2f} left px"
    )
    assert np.median(error) <= 1.0 and error.mean() <= 1.0
    assert np.median(unrefined) > 1.0, "the calibration drift should have needed the refinement"
    assert np.median(error) < 0.6 * np.median(unrefined)
    assert reg.ssim > reg.ssim_unrefined
    assert reg.control_point_error_px is not None and not reg.flags


def test_per_point_temperature_and_canopy_cwsi_match_truth(capture, fused):
    truth = capture["ground_truth"]["canopy"]
    rows, cols = fused.pixels[:, 0], fused.pixels[:, 1]
    error = fused.temperature_c - capture["left_temperature"][rows, cols]
    summary = fused.summary
    print(
        f"\nper-point temperature error: MAE {np.abs(error).mean():.3f} degC, median {np.median(np.abs(error)):.3f}, "
        f"p95 {np.percentile(np.abs(error), 95):.3f}, bias {error.mean():+.3f} over {len(error)} points; "
        f"canopy CWSI {summary['canopy_cwsi']:.4f} vs truth {truth['canopy_cwsi']:.4f}; "
        f"T_wet {summary['t_wet_c']:.2f} vs {truth['wet_ref_temp_c']:.2f} degC"
    )
    assert np.abs(error).mean() < 0.3
    assert abs(summary["t_wet_c"] - truth["wet_ref_temp_c"]) < 0.15
    assert summary["t_dry_c"] == pytest.approx(truth["dry_ref_temp_c"])
    assert abs(summary["canopy_cwsi"] - truth["canopy_cwsi"]) <= 0.02
    assert (
        summary["ok"]
        and summary["cwsi_clipped_low"] + summary["cwsi_clipped_high"] < 0.01 * summary["points"]
    )
    # every plant found, each with its own CWSI close to the truth (matched by position)
    w2l = capture["world_to_left"]
    for plant in truth["plants"]:
        centre = w2l[:3, :3] @ np.asarray(plant["pot_centre_m"]) + w2l[:3, 3]
        nearest = min(
            summary["plants"],
            key=lambda p: np.hypot(p["centre_m"][0] - centre[0], p["centre_m"][1] - centre[1]),
        )
        assert abs(nearest["cwsi"] - plant["cwsi"]) < 0.05, (plant["index"], nearest["cwsi"], plant["cwsi"])


def test_frames_of_different_triggers_are_refused(capture):
    meta = {
        "left": {"trigger_id": "t1", "capture_ns": 0},
        "right": {"trigger_id": "t1", "capture_ns": 0},
        "thermal": {"trigger_id": "t2", "capture_ns": 0},
    }
    with pytest.raises(ReconstructionError, match="different triggers"):
        process_capture(
            capture["left"], capture["right"], capture["thermal"], _geometry(capture), 25.0, frames_meta=meta
        )
    meta["thermal"] = {"trigger_id": "t1", "capture_ns": 900_000_000}
    with pytest.raises(ReconstructionError, match="differ by 900 ms"):
        process_capture(
            capture["left"], capture["right"], capture["thermal"], _geometry(capture), 25.0, frames_meta=meta
        )


def test_thermal_from_another_position_is_flagged(capture):
    moved = render_gantry_capture(0, width=WIDTH, height=HEIGHT, fx=FX, gantry_mm=(30.0, 0.0, 0.0))
    result = process_capture(capture["left"], capture["right"], moved["thermal"], _geometry(capture), 25.0)
    assert not result.summary["ok"]
    assert any("search limit" in f or "SSIM" in f for f in result.summary["flags"])


def test_too_few_features_is_refused(capture):
    blurred = [cv2.GaussianBlur(capture[k], (0, 0), 12) for k in ("left", "right")]
    with pytest.raises(ReconstructionError, match="feature matches"):
        process_capture(*blurred, capture["thermal"], _geometry(capture), 25.0)
    with pytest.raises(ReconstructionError, match="feature matches"):  # thresholds that miss the canopy
        process_capture(
            capture["left"],
            capture["right"],
            capture["thermal"],
            _geometry(capture),
            25.0,
            ThermalConfig(hue=(140, 170)),
        )


def test_no_wet_reference_in_view_is_refused(capture):
    away = render_gantry_capture(0, width=WIDTH, height=HEIGHT, fx=FX, gantry_mm=(300.0, -150.0, 0.0))
    with pytest.raises(ReconstructionError, match="no wet reference in view"):
        process_capture(away["left"], away["right"], away["thermal"], _geometry(away), 25.0)
    with pytest.raises(ReconstructionError, match="outside"):
        process_capture(
            capture["left"],
            capture["right"],
            capture["thermal"],
            _geometry(capture),
            25.0,
            ThermalConfig(wet_region_thermal_px=(370, 10, 420, 40)),
        )
    # a configured region on the plate gives the same T_wet as detection
    region = ThermalConfig(wet_region_thermal_px=(68, 14, 100, 46))
    fused = process_capture(
        capture["left"], capture["right"], capture["thermal"], _geometry(capture), 25.0, region
    )
    assert fused.summary["wet_reference"]["source"] == "configured"
    assert abs(fused.summary["t_wet_c"] - capture["ground_truth"]["canopy"]["wet_ref_temp_c"]) < 0.15
    # a region on dry soil is not a wet reference: the result is flagged, not silently used
    soil = ThermalConfig(wet_region_thermal_px=(150, 5, 180, 30))
    fused = process_capture(
        capture["left"], capture["right"], capture["thermal"], _geometry(capture), 25.0, soil
    )
    assert not fused.summary["ok"] and any("not below the air" in f for f in fused.summary["flags"])


def test_kmeans_keeps_a_second_body_of_leaves_and_drops_only_the_soil_fringe():
    # fresh seed 3340: two plants (24.9 and 27.9 degC) touching in the image made one region, and the
    # filter dropped the hotter plant whole as "soil" (CWSI -0.033, unflagged)
    rng = np.random.default_rng(1)
    cool, warm, fringe = rng.normal(24.0, 0.3, 600), rng.normal(28.0, 0.3, 350), rng.normal(33.0, 0.3, 50)
    temps = np.r_[cool, warm, fringe]
    depth = np.r_[rng.uniform(2, 12, 600), rng.uniform(2, 12, 350), rng.uniform(0, 0.8, 50)]
    groups = np.zeros(len(temps), int)
    config = ThermalConfig()
    keep = kmeans_filter(temps, groups, config, depth)
    assert keep[:950].all() and not keep[950:].any()
    assert kmeans_leaf_groups(temps, groups, config, depth) == 1
    # without the distances (the old rule) the warm plant is dropped: what the edge test prevents
    assert not kmeans_filter(temps, groups, config)[600:950].any()
    # a soil fringe at the edge is still removed when the distances are given
    edge_only = np.r_[cool, fringe]
    keep = kmeans_filter(edge_only, np.zeros(650, int), config, np.r_[depth[:600], depth[950:]])
    assert keep[:600].all() and not keep[600:].any()
    with pytest.raises(ValueError, match="one finite distance"):
        kmeans_filter(temps, groups, config, np.r_[depth[:-1], np.nan])
    with pytest.raises(ValueError, match="one finite distance"):
        kmeans_filter(temps, groups, config, depth[:10])


def test_two_means_kmeans_filter_and_cwsi_clipping():
    rng = np.random.default_rng(0)
    leaves, soil = rng.normal(24.0, 0.4, 900), rng.normal(30.0, 0.4, 100)
    labels, low, high = two_means_1d(np.r_[leaves, soil])
    assert (labels[:900] == 0).all() and (labels[900:] == 1).all()
    assert low == pytest.approx(leaves.mean()) and high == pytest.approx(soil.mean())
    groups = np.zeros(1000, int)
    keep = kmeans_filter(np.r_[leaves, soil], groups, ThermalConfig())
    assert keep[:900].all() and not keep[900:].any()
    # one plant with a smooth spread: nothing is "soil", nothing is removed
    spread = rng.uniform(22.0, 23.5, 500)
    assert kmeans_filter(spread, np.zeros(500, int), ThermalConfig()).all()
    cwsi, low_count, high_count = cwsi_values(np.array([10.0, 18.0, 25.0, 32.0, 40.0]), 18.0, 32.0)
    np.testing.assert_allclose(cwsi, [0.0, 0.0, 0.5, 1.0, 1.0])
    assert (low_count, high_count) == (1, 1)
    with pytest.raises(ReconstructionError, match="not above"):
        cwsi_values(np.array([20.0]), 25.0, 25.0)


def _write_run(run_dir, capture, *, drop_right: bool = False):
    """A recorded gantry run as host.recorder lays it out (manifest, frames.jsonl, frame files)."""
    frames_dir = run_dir / "frames"
    frames_dir.mkdir(parents=True)
    cc, tc = capture["colour_camera"], capture["thermal_camera"]
    truth = dict(capture["ground_truth"])
    truth["thermal_geometry"] = {"thermal_from_colour": capture["thermal_from_left"].tolist()}
    lines = []
    for stream in ("left", "right", "thermal"):
        if stream == "right" and drop_right:
            continue
        if stream == "thermal":
            name = "000000_ir_thermal.tiff"
            cv2.imwrite(str(frames_dir / name), capture["thermal"].astype(np.float32))
            meta = {"camera": "ir", "intrinsics": tc, "ground_truth": truth}
        else:
            name = f"000000_stereo_{stream}.png"
            cv2.imwrite(str(frames_dir / name), cv2.cvtColor(capture[stream], cv2.COLOR_RGB2BGR))
            meta = {
                "camera": "stereo",
                "intrinsics": cc,
                "stereo": {"baseline_m": capture["baseline_m"], "rectified": True},
            }
        lines.append(
            {
                **meta,
                "stream": stream,
                "step": 0,
                "trigger_id": "run1-s0",
                "capture_ns": 1_765_000_000_000_000_000,
                "file": f"frames/{name}",
                "pose": {"x_mm": 0.0, "y_mm": 0.0, "z_mm": 0.0},
            }
        )
    (run_dir / "manifest.json").write_text(json.dumps({"status": "complete", "plan": "gantry"}))
    (run_dir / "frames.jsonl").write_text("\n".join(json.dumps(line, default=str) for line in lines) + "\n")


def test_process_thermal_run_writes_csv_ply_and_pictures(tmp_path, capture):
    run_dir = tmp_path / "sim" / "run1"
    _write_run(run_dir, capture)
    summary = process_thermal_run(run_dir)
    assert summary["processed"] == 1 and summary["failed"] == 0
    row = summary["captures"][0]
    # true geometry from the metadata, no drift: CWSI as good as with the refinement
    assert abs(row["canopy_cwsi"] - capture["ground_truth"]["canopy"]["canopy_cwsi"]) <= 0.02
    assert row["air_temp_source"] == "simulated ground truth"
    out = run_dir / "products" / "thermal"
    csv_text = (out / "thermal_cwsi.csv").read_text().splitlines()
    assert csv_text[0].startswith("step,trigger_id") and len(csv_text) == 2
    from host.cloud import read_ply

    cloud = read_ply(row["files"]["ply"])
    assert {"temperature", "cwsi"} <= set(cloud.extra) and len(cloud.points) == row["points"]
    for png in (row["files"]["png"], out / "cwsi_timeline.png"):
        assert cv2.imread(str(png)) is not None
    # the CLI over the same function; a step without its right frame is reported, not fused
    broken = tmp_path / "sim" / "run2"
    _write_run(broken, capture, drop_right=True)
    assert main_thermal(["run", str(broken)]) == 1
    failed = json.loads((broken / "products" / "thermal" / "thermal_summary.json").read_text())
    assert "without its left/right colour pair" in failed["captures"][0]["error"]
    assert main_thermal(["timeline", str(run_dir), str(broken), "--out", str(tmp_path / "day.png")]) == 0


def test_orb_features_register_as_well(capture, fused):
    orb = process_capture(
        capture["left"],
        capture["right"],
        capture["thermal"],
        _geometry(capture),
        capture["ground_truth"]["canopy"]["air_temp_c"],
        ThermalConfig(detector="orb"),
    )
    assert np.hypot(*np.subtract(orb.registration.offset_px, fused.registration.offset_px)) <= 0.5
    assert abs(orb.summary["canopy_cwsi"] - capture["ground_truth"]["canopy"]["canopy_cwsi"]) <= 0.02


def test_wet_reference_partly_under_a_leaf_is_found_in_a_smaller_window():
    # 21 °C wet panel 24x24 px, a warm leaf covering all but its 12x24 px left part
    thermal = np.full((120, 160), 30.0) + np.random.default_rng(3).normal(0, 0.05, (120, 160))
    thermal[40:64, 60:84] = 21.0 + np.random.default_rng(4).normal(0, 0.05, (24, 24))
    canopy = np.zeros(thermal.shape, bool)
    canopy[30:75, 72:110] = True
    thermal[canopy] = 27.0
    wet = find_wet_reference(thermal, canopy, 28.0, ThermalConfig())
    x0, y0, x1, y1 = wet.region_thermal_px
    assert x1 - x0 < 21 and 60 <= x0 and x1 <= 72 and 40 <= y0 and y1 <= 64
    assert abs(wet.temp_c - 21.0) < 0.05
    # a sliver of reference narrower than the smallest window is still refused, with the size named
    canopy[30:75, 66:110] = True
    thermal[canopy] = 27.0
    with pytest.raises(ReconstructionError, match="no wet reference in view.*7x7 px"):
        find_wet_reference(thermal, canopy, 28.0, ThermalConfig())
