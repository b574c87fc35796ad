"""host.sfm against the Middlebury temple ring (real images, calibrated cameras) and on bad input."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from agent.errors import ReconstructionError
from host.sfm import (
    Intrinsics,
    SfmOptions,
    angle_pairs,
    camera_centre,
    centre_errors,
    load_middlebury_angles,
    load_middlebury_cameras,
    ring_pairs,
    run_sfm,
    similarity_fit,
    turntable_cam_from_table,
)


@pytest.fixture(scope="module")
def temple(shared_data):
    folder = shared_data / "middlebury_multiview" / "templeSparseRing"
    calibrations, truth = load_middlebury_cameras(folder / "templeSR_par.txt")
    names = sorted(truth)
    k = calibrations[names[0]]
    intrinsics = Intrinsics(k[0, 0], k[1, 1], k[0, 2], k[1, 2], 640, 480)
    return folder, names, intrinsics, truth


@pytest.fixture(scope="module")
def temple_model(temple):
    # pairs chosen by the ring's angles (what a turntable knows), as bench/sfm_bench.py runs it
    folder, names, intrinsics, _ = temple
    angles = load_middlebury_angles(folder / "templeSR_ang.txt")
    return run_sfm(folder, names, intrinsics, pair_angles_deg=angles)


@pytest.mark.slow  # the module's 16-view temple reconstruction
def test_temple_ring_registers_every_view_with_fixed_intrinsics(temple, temple_model):
    _, names, intrinsics, _ = temple
    assert temple_model.registered_names == names
    assert temple_model.quality == []
    camera = temple_model.reconstruction.cameras[1]
    # known K kept fixed (COLMAP's principal point is half a pixel off OpenCV's)
    assert camera.params[0] == pytest.approx(intrinsics.fx)
    assert camera.params[2] == pytest.approx(intrinsics.cx + 0.5)
    assert temple_model.mean_reprojection_px < 0.5
    assert temple_model.mean_track_length > 2.0
    assert len(temple_model.points) > 1000


def test_right_intrinsics_pass_every_check(temple_model):
    from host.sfm import assess_sfm

    verdict = assess_sfm(temple_model)
    checks = {c["check"]: c for c in verdict["checks"]}
    assert verdict["trustworthy"] and verdict["quality"] == []
    # right K: the free focal stays within 8 % (0.066 with affine features and >= 3-view tracks only,
    # < 0.05 with two-view tracks); 1.5x wrong drifts back by more than 15 % (tests/host/test_cli_sfm.py)
    assert checks["focal_consistency"]["passed"] and abs(checks["focal_consistency"]["figure"]) < 0.08


def test_temple_camera_centres_within_2mm_of_ground_truth(temple, temple_model):
    errors = centre_errors(temple_model, temple[3])
    assert errors["compared"] == 16
    assert errors["mean_m"] < 0.0015  # 0.84 mm (plain fixed-intrinsics pycolmap: 1.95 mm, 13 views)
    assert errors["max_m"] < 0.003
    # templeSR0001 and templeSR0011 were shot from the same viewpoint
    twins = [camera_centre(temple_model.cam_from_world[n]) for n in ("templeSR0001.png", "templeSR0011.png")]
    scale = similarity_fit(
        np.array([camera_centre(temple_model.cam_from_world[n]) for n in temple[1]]),
        np.array([camera_centre(temple[3][n]) for n in temple[1]]),
    ).scale
    assert np.linalg.norm(twins[0] - twins[1]) * scale < 0.003


@pytest.mark.slow
def test_wrong_focal_length_is_refused_when_pose_priors_are_known(temple):
    folder, names, intrinsics, truth = temple
    wrong = Intrinsics(intrinsics.fx * 0.7, intrinsics.fy * 0.7, intrinsics.cx, intrinsics.cy, 640, 480)
    with pytest.raises(ReconstructionError, match=r"sfm/(alignment|mapping|intrinsics)"):
        run_sfm(folder, names, wrong, prior_poses=truth)


def test_right_intrinsics_with_priors_give_a_model_in_the_prior_frame(temple):
    folder, names, intrinsics, truth = temple
    result = run_sfm(folder, names[:8], intrinsics, prior_poses=truth)
    assert result.alignment is not None
    for name in result.registered_names:
        assert np.linalg.norm(camera_centre(result.cam_from_world[name]) - camera_centre(truth[name])) < 0.005


def test_blurred_views_fail_at_the_feature_stage(temple, tmp_path):
    folder, names, intrinsics, _ = temple
    for name in names:
        cv2.imwrite(str(tmp_path / name), cv2.GaussianBlur(cv2.imread(str(folder / name)), (0, 0), 6))
    with pytest.raises(ReconstructionError, match="sfm/features"):
        run_sfm(tmp_path, names, intrinsics, options=SfmOptions(pre_blur_sigma_px=0))


def test_too_few_images_and_missing_files_are_input_errors(temple, tmp_path):
    folder, names, intrinsics, _ = temple
    with pytest.raises(ReconstructionError, match="sfm/input"):
        run_sfm(folder, names[:2], intrinsics)
    with pytest.raises(ReconstructionError, match="sfm/input"):
        run_sfm(tmp_path, names, intrinsics)


def test_similarity_fit_recovers_a_known_transform():
    rng = np.random.default_rng(1)
    source = rng.normal(size=(20, 3))
    rotation = cv2.Rodrigues(np.array([0.3, -0.2, 1.1]))[0]
    target = 2.5 * source @ rotation.T + np.array([1.0, -2.0, 0.5])
    fit = similarity_fit(source, target)
    assert fit.scale == pytest.approx(2.5)
    assert np.allclose(fit.rotation, rotation)
    assert fit.rms < 1e-9


def test_turntable_pose_matches_the_simulator_convention():
    # a table point at X sits at Rz(a) X in the world after the table turned by a (counter-clockwise)
    world_to_cam = np.eye(4)
    world_to_cam[:3, 3] = [0.0, 0.0, 0.5]
    point = np.array([0.1, 0.0, 0.0, 1.0])
    a = math.radians(30.0)
    turned = np.array([math.cos(a) * 0.1, math.sin(a) * 0.1, 0.0, 1.0])
    assert np.allclose(turntable_cam_from_table(world_to_cam, 30.0) @ point, world_to_cam @ turned)


def test_ring_pairs_wrap_around():
    pairs = ring_pairs(["a", "b", "c", "d", "e", "f"], 2)
    assert ("a", "f") in pairs and ("a", "e") in pairs and ("b", "f") in pairs
    assert ("a", "d") not in pairs
    assert len(pairs) == 12


def test_angle_pairs_close_the_loop_and_keep_a_view_across_a_gap_linked():
    # 10 deg steps from 0 to 300: the window (25 deg) pairs neighbours up to two steps apart and no
    # further; the 60 deg gap is wider than the window and both its sides have nearer partners
    angles = {f"v{a:03d}": float(a) for a in range(0, 301, 10)}
    pairs = set(angle_pairs(angles, 25.0))
    assert ("v000", "v010") in pairs and ("v000", "v020") in pairs and ("v000", "v030") not in pairs
    assert ("v000", "v300") not in pairs
    assert all(a < b for a, b in pairs)
    assert len(pairs) < len(angles) * (len(angles) - 1) / 2 / 4  # far fewer than exhaustive
    # a sparse ring (40 deg steps, wrapping at 360) with the same window: every view still gets its
    # two nearest, so the ring stays connected and closes
    sparse = {f"s{a:03d}": float(a) - 180.0 for a in range(0, 360, 40)}
    pairs = set(angle_pairs(sparse, 25.0))
    assert ("s000", "s320") in pairs and ("s000", "s040") in pairs
    assert len(pairs) == len(sparse)


def test_middlebury_angles_put_every_view_on_one_ring(temple):
    folder, names, _, truth = temple
    angles = load_middlebury_angles(folder / "templeSR_ang.txt")
    assert sorted(angles) == names
    # the azimuth of each true camera centre about the ring's axis differs from its angle by one
    # constant (the frames' origins differ), flipped views included
    centres = np.array([camera_centre(truth[n]) for n in names])
    offsets = centres - centres.mean(axis=0)
    axes = np.linalg.svd(offsets)[2]
    azimuth = np.degrees(np.arctan2(offsets @ np.cross(axes[2], axes[0]), offsets @ axes[0]))
    sign = (
        1.0
        if np.corrcoef(np.unwrap(np.radians(azimuth)), np.unwrap(np.radians([angles[n] for n in names])))[
            0, 1
        ]
        > 0
        else -1.0
    )
    difference = (sign * azimuth - np.array([angles[n] for n in names]) + 180.0) % 360.0 - 180.0
    spread = np.abs((difference - difference[0] + 180.0) % 360.0 - 180.0)
    assert spread.max() < 10.0


def test_bad_angles_are_input_errors(temple, tmp_path):
    folder, names, intrinsics, _ = temple
    with pytest.raises(ReconstructionError, match="sfm/input: no angle"):
        run_sfm(folder, names, intrinsics, pair_angles_deg={names[0]: 0.0})
    with pytest.raises(ReconstructionError, match="sfm/input: the angle"):
        run_sfm(folder, names, intrinsics, pair_angles_deg={n: math.nan for n in names})
    bad = tmp_path / "ang.txt"
    bad.write_text("82.1 lon templeSR0001.png\n")
    with pytest.raises(ReconstructionError, match="line 1"):
        load_middlebury_angles(bad)


def test_command_line_reports_centre_errors_and_writes_products(
    temple, temple_model, tmp_path, capsys, monkeypatch
):
    """The CLI's own path (argument parsing, Middlebury cameras, centre errors, products) on the model
    the tests above checked: the CLI asks for exactly that reconstruction, so it is not run twice."""
    import json

    import host.sfm as sfm_module
    from host.sfm import main_sfm

    folder, names, intrinsics, _ = temple
    asked = []

    def same_reconstruction(images_dir, names_, intrinsics_, masks=None, options=None, pair_angles_deg=None):
        asked.append((images_dir, names_, intrinsics_, masks, options, pair_angles_deg))
        return temple_model

    monkeypatch.setattr(sfm_module, "run_sfm", same_reconstruction)
    code = main_sfm(
        [str(folder), "--middlebury-par", str(folder / "templeSR_par.txt"), "--out", str(tmp_path)]
    )
    assert code == 0
    # temple_model's images and K (the CLI was given no angles: it matches exhaustively)
    assert asked == [(folder, names, intrinsics, None, SfmOptions(), None)]
    out = capsys.readouterr().out
    summary = json.loads(
        out[out.rindex("\n{\n") + 1 :] if not out.startswith("{") else out
    )  # after log lines
    assert summary["registered"] == 16
    assert summary["centre_error_vs_truth"]["mean_m"] < 0.002
    for name in ("sparse.ply", "sparse.png", "sparse_cameras.json"):
        assert (tmp_path / name).is_file()
    with pytest.raises(SystemExit):  # no intrinsics given: argparse refuses
        main_sfm([str(folder)])
