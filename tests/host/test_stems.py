"""Stem diameters: circle fits, filters, synthetic stereo scans and the simulated stems scene."""

from __future__ import annotations

import csv
import json

import cv2
import numpy as np
import pytest

from agent.errors import ReconstructionError
from host.stems import (
    axis_from_normals,
    fit_circle_kasa,
    fit_circle_taubin,
    match_to_truth,
    measure_stem,
    measure_stems_in_cloud,
    otsu_threshold,
    process_stems_run,
    refine_circle_along_rays,
    refine_circle_lm,
    render_stems_pair,
    synthetic_stem_scan,
)
from host.stereo import reconstruct_pair


def _arc(radius, centre, degrees, count, rng, noise=0.0):
    angles = np.radians(rng.uniform(-degrees / 2, degrees / 2, count)) - np.pi / 2
    points = np.column_stack([np.cos(angles), np.sin(angles)]) * radius + centre
    return points + rng.normal(0, noise, points.shape)


def test_circle_fits_recover_exact_arc():
    rng = np.random.default_rng(0)
    xy = _arc(0.01, [0.02, 0.38], 150, 400, rng)
    for fit in (fit_circle_kasa, fit_circle_taubin):
        cx, cy, r = fit(xy)
        assert (cx, cy, r) == pytest.approx((0.02, 0.38, 0.01), abs=1e-9)
    (cx, cy, r), residuals, _ = refine_circle_lm(xy, (0.021, 0.379, 0.012))
    assert r == pytest.approx(0.01, abs=1e-9) and np.abs(residuals).max() < 1e-9


def test_robust_lm_ignores_points_outside_the_circle():
    rng = np.random.default_rng(1)
    xy = np.vstack([_arc(0.01, [0, 0.38], 160, 600, rng, 2e-4), _arc(0.015, [0, 0.38], 60, 80, rng)])
    (_, _, r), _, weights = refine_circle_lm(xy, fit_circle_taubin(xy))
    assert r == pytest.approx(0.01, abs=2e-4)
    assert weights[600:].mean() < 0.05


def test_ray_refinement_removes_depth_noise_bias():
    """Noise along the viewing rays (the camera at the origin): geometric distances read the radius
    low, the ray model does not."""
    rng = np.random.default_rng(2)
    geometric, along_rays = [], []
    for _ in range(10):
        x = rng.uniform(-0.999, 0.999, 3000) * 0.0045
        angle = np.arcsin(x / 0.0045)
        xy = np.array([0.02, 0.38]) + 0.0045 * np.column_stack([np.sin(angle), -np.cos(angle)])
        rays = xy / np.linalg.norm(xy, axis=1, keepdims=True)
        xy = xy + rays * rng.normal(0, 0.00095, (len(xy), 1))
        start, _, _ = refine_circle_lm(xy, fit_circle_taubin(xy))
        geometric.append(start[2])
        along_rays.append(refine_circle_along_rays(xy, start)[0][2])
    assert np.mean(geometric) < 0.0045 - 2e-4  # ~0.35 mm low in radius
    assert abs(np.mean(along_rays) - 0.0045) < 5e-5


def test_otsu_splits_two_modes():
    rng = np.random.default_rng(3)
    values = np.concatenate([rng.normal(0.2, 0.03, 500), rng.normal(0.8, 0.03, 300)])
    assert 0.3 < otsu_threshold(values) < 0.7


def test_axis_from_normals_of_a_cylinder():
    angles = np.linspace(0, np.pi, 50)
    axis = np.array([0.1, 0.2, 1.0]) / np.linalg.norm([0.1, 0.2, 1.0])
    u = np.cross(axis, [1, 0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    normals = np.outer(np.cos(angles), u) + np.outer(np.sin(angles), v)
    assert abs(axis_from_normals(normals) @ axis) == pytest.approx(1.0, abs=1e-9)


@pytest.mark.slow
def test_synthetic_stereo_stems_mae_within_1mm():
    """Front-half cylinders 0.38 m away seen by a 38 mm stereo pair (0.25 px disparity noise, ~1 mm
    in depth), with a leaf or a collar and 2 % outliers, diameters 9-35 mm."""
    rng = np.random.default_rng(10)
    errors = []
    for _ in range(16):
        diameter = rng.uniform(0.009, 0.035)
        scan = synthetic_stem_scan(diameter, rng)
        fit = measure_stem(scan["points"], scan["ground_normal"], scan["ground_d"])
        errors.append(fit.diameter_m - diameter)
        assert fit.arc_coverage_deg >= 90 and fit.rms_residual_m < 0.004
        assert abs(np.dot(fit.axis, scan["axis"])) > np.cos(np.radians(3))
    # goal 1.0 mm; this deterministic set measures ~0.1 mm, so guard well below the goal
    assert np.mean(np.abs(errors)) <= 0.0005


def test_measure_stem_refuses_too_few_band_points():
    rng = np.random.default_rng(4)
    scan = synthetic_stem_scan(0.02, rng, attachment=None)
    with pytest.raises(ReconstructionError):
        measure_stem(scan["points"], scan["ground_normal"], scan["ground_d"], band_m=(0.3, 0.35))


@pytest.fixture(scope="module")
def stems_pair():
    return render_stems_pair(seed=0)


def test_simulated_stems_scene_full_pipeline(stems_pair):
    """Rendered stereo pair -> SGBM -> ground plane, upright columns -> diameters vs scene truth."""
    intrinsics = stems_pair["intrinsics"]
    stereo = reconstruct_pair(
        stems_pair["left"],
        stems_pair["right"],
        focal_px=intrinsics["fx"],
        baseline_m=stems_pair["baseline_m"],
        cx=intrinsics["cx"],
        cy=intrinsics["cy"],
        match_depth_range_m=(0.25, 0.8),
        use_filled=False,
    )
    scan = measure_stems_in_cloud(stereo.points, stereo.colors)
    truth = stems_pair["truth"]["stems"]
    matches = match_to_truth([f.centre_m for f in scan.fits], truth, stems_pair["world_to_cam"])
    assert len(scan.fits) == len(truth) and all(m is not None for m in matches)
    assert len({m["name"] for m in matches}) == len(truth)
    errors = [f.diameter_m - m["diameter_m"] for f, m in zip(scan.fits, matches, strict=True)]
    assert np.mean(np.abs(errors)) <= 0.001
    # the ground plane: the camera stands 0.16 m above the soil in this scene
    assert scan.ground_d == pytest.approx(0.16, abs=0.003)


def test_process_stems_run_writes_csv_and_sections(tmp_path, stems_pair):
    run = tmp_path / "field" / "run1"
    (run / "frames").mkdir(parents=True)
    lines = []
    for stream in ("left", "right"):
        cv2.imwrite(str(run / "frames" / f"{stream}.png"), stems_pair[stream])
        lines.append(
            json.dumps(
                {
                    "camera": "stereo",
                    "stream": stream,
                    "trigger_id": 3,
                    "step": 0,
                    "file": f"frames/{stream}.png",
                    "intrinsics": stems_pair["intrinsics"],
                    # as the simulated stereo camera publishes it: no depth range, so
                    # the disparity search is estimated from the pair
                    "stereo": {"baseline_m": 0.038, "rectified": True},
                    "ground_truth": stems_pair["truth"],
                    "camera_pose": {"world_to_cam": np.asarray(stems_pair["world_to_cam"]).tolist()},
                }
            )
        )
    (run / "frames.jsonl").write_text("\n".join(lines) + "\n")
    (run / "manifest.json").write_text(json.dumps({"status": "complete"}))
    summary = process_stems_run(run)
    with open(run / "products" / "stems.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert summary["stems"] == len(rows) == 5
    assert cv2.imread(str(run / "products" / "stems_3_classes.png")) is not None
    for row in rows:
        assert (run / "products" / row["picture"]).exists()
        assert float(row["arc_coverage_deg"]) > 90
    truth = sorted(s["diameter_m"] for s in stems_pair["truth"]["stems"])
    measured = sorted(float(r["diameter_m"]) for r in rows)
    assert np.max(np.abs(np.subtract(measured, truth))) < 0.003
    # simulated frames carry the truth: every stem is matched and the run reports its error
    check = summary["truth_check"]
    assert check["matched"] == 5 and check["unmatched"] == 0 and check["mae_mm"] <= 1.0
    assert all(float(r["truth_diameter_m"]) > 0 for r in rows)
