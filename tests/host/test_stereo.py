"""Stereo: Middlebury accuracy against a plain SGBM baseline, hole filling, geometry, run products."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from agent.errors import ReconstructionError
from host.cloud import read_ply
from host.stereo import (
    StereoParams,
    compute_disparity,
    disparity_range_for_rig,
    disparity_to_points,
    estimate_disparity_range,
    evaluate_disparity,
    fill_disparity_holes,
    left_right_check,
    load_middlebury_scene,
    params_for_range,
    process_stereo_run,
    q_from_rectified,
    reconstruct_pair,
    textbook_sgbm,
)

SCENES = ["tsukuba", "venus", "teddy", "cones"]


@pytest.mark.parametrize("name", SCENES)
def test_middlebury_raw_no_worse_than_plain_sgbm_and_filled_dense(shared_data, name):
    scene = load_middlebury_scene(shared_data / "middlebury_stereo" / name)
    baseline = textbook_sgbm(scene.left, scene.right, scene.num_disparities)
    base = evaluate_disparity(baseline, np.isfinite(baseline), scene.truth, scene.nonocc)
    result = compute_disparity(
        scene.left, scene.right, params_for_range(scene.left, 0, scene.num_disparities)
    )
    raw = evaluate_disparity(result.disparity, result.valid, scene.truth, scene.nonocc)
    filled = evaluate_disparity(result.filled, np.ones_like(result.valid), scene.truth, scene.nonocc)
    assert raw["bad_rate"] <= base["bad_rate"] and raw["mae"] <= base["mae"]
    assert raw["density"] > 0.9
    assert np.isfinite(result.filled).all() and filled["density"] == 1.0
    # measured 1.3-6.9 % bad, 0.22-0.54 px MAE (mean filling smears the occlusions of teddy and cones)
    assert filled["bad_rate"] < 0.1 and filled["mae"] < 0.8


def test_fill_takes_mean_of_finest_window_with_valid_pixels():
    disparity = np.arange(100, dtype=np.float32).reshape(10, 10)
    valid = np.ones((10, 10), bool)
    valid[4, 4] = False  # a single hole: mean of its 8 neighbours
    valid[0:3, 7:10] = False  # a 3x3 hole in the corner
    filled = fill_disparity_holes(np.where(valid, disparity, np.nan), valid)
    assert filled[4, 4] == pytest.approx(np.mean([33, 34, 35, 43, 45, 53, 54, 55]))
    # corner hole pixel (0, 9) has no valid 3x3 neighbour; its 7x7 window (rows 0-3, cols 6-9) does
    window = disparity[0:4, 6:10][valid[0:4, 6:10]]
    assert filled[0, 9] == pytest.approx(window.mean())
    window = disparity[0:5, 5:10][valid[0:5, 5:10]]
    assert filled[1, 8] == pytest.approx(window.mean())
    # edge pixel (2, 7) of the hole sees valid pixels in its own 3x3 window
    window = disparity[1:4, 6:9][valid[1:4, 6:9]]
    assert filled[2, 7] == pytest.approx(window.mean())
    assert np.array_equal(filled[valid], disparity[valid])


def test_fill_refuses_map_without_valid_pixels():
    with pytest.raises(ReconstructionError):
        fill_disparity_holes(np.full((5, 5), np.nan, np.float32), np.zeros((5, 5), bool))


def test_left_right_check_rejects_inconsistent_pixels():
    left = np.full((2, 8), 2.0, np.float32)
    right = np.full((2, 8), 2.0, np.float32)
    right[0, 3] = 6.0  # left pixel (0, 5) maps to right (0, 3), which disagrees
    valid = np.ones((2, 8), bool)
    checked = left_right_check(left, right, valid, valid, 1.0)
    assert not checked[0, 5] and checked[1, 5]
    assert not checked[:, :2].any()  # x - d falls outside the right image


def test_disparity_range_estimated_from_the_pair(shared_data):
    scene = load_middlebury_scene(shared_data / "middlebury_stereo" / "cones")
    low, count = estimate_disparity_range(scene.left, scene.right)
    truth = scene.truth[scene.nonocc]
    assert low <= np.percentile(truth, 1) and low + count - 1 >= np.percentile(truth, 99.5)
    assert count <= 128  # cones spans 0-59 px: the search stays tight


def test_rig_disparity_range():
    low, count = disparity_range_for_rig(1000.0, 0.06, 0.3, 1.5)
    assert low == 40 and count % 16 == 0 and low + count - 1 >= 200
    with pytest.raises(ReconstructionError):
        disparity_range_for_rig(1000.0, 0.06, 1.0, 0.5)


def test_reprojection_matches_opencv_and_cuts_depth():
    rng = np.random.default_rng(0)
    disparity = rng.uniform(5, 60, (30, 40)).astype(np.float32)
    valid = rng.random((30, 40)) > 0.3
    q = q_from_rectified(800.0, 20.0, 15.0, 0.05)
    points, _, pixels = disparity_to_points(disparity, valid, q, None, (0.0, 100.0))
    reference = cv2.reprojectImageTo3D(disparity, q)
    np.testing.assert_allclose(points, reference[pixels[:, 0], pixels[:, 1]], rtol=1e-5)
    assert len(points) == valid.sum()
    near, _, _ = disparity_to_points(disparity, valid, q, None, (0.0, 2.0))
    assert np.all(near[:, 2] <= 2.0) and len(near) == (valid & (800 * 0.05 / disparity <= 2.0)).sum()


def _textured_plane_pair(disparity_px: int, size=(240, 320), seed=1):
    rng = np.random.default_rng(seed)
    texture = cv2.resize(
        rng.integers(0, 256, (size[0] // 3, (size[1] + disparity_px) // 3 + 1), np.uint8),
        ((size[1] + disparity_px) // 3 * 3 + 3, size[0]),
        interpolation=cv2.INTER_CUBIC,
    )
    left = texture[:, : size[1]]
    right = texture[:, disparity_px : disparity_px + size[1]]  # imL(x) == imR(x - d)
    return cv2.cvtColor(left, cv2.COLOR_GRAY2BGR), cv2.cvtColor(right, cv2.COLOR_GRAY2BGR)


def test_reconstruct_plane_depth():
    focal, baseline, d = 600.0, 0.038, 57
    left, right = _textured_plane_pair(d)
    products = reconstruct_pair(
        left, right, focal_px=focal, baseline_m=baseline, match_depth_range_m=(0.25, 0.8), use_filled=False
    )
    depth = products.points[:, 2]
    assert len(depth) > 0.6 * left.shape[0] * left.shape[1]
    assert np.median(depth) == pytest.approx(focal * baseline / d, rel=0.01)
    assert products.colors.shape == (len(depth), 3)


def test_stereo_params_validate():
    with pytest.raises(ValueError):
        StereoParams(0, 40)
    with pytest.raises(ValueError):
        StereoParams(0, 64, block_size=4)


def test_process_stereo_run_writes_products(tmp_path):
    run = tmp_path / "rig" / "run1"
    (run / "frames").mkdir(parents=True)
    focal, baseline, d = 600.0, 0.038, 57
    left, right = _textured_plane_pair(d)
    lines = []
    for stream, image in (("left", left), ("right", right)):
        cv2.imwrite(str(run / "frames" / f"{stream}.png"), image)
        lines.append(
            json.dumps(
                {
                    "camera": "stereo",
                    "stream": stream,
                    "trigger_id": 7,
                    "step": 0,
                    "file": f"frames/{stream}.png",
                    "width": 320,
                    "height": 240,
                    "intrinsics": {
                        "fx": focal,
                        "fy": focal,
                        "cx": 159.5,
                        "cy": 119.5,
                        "width": 320,
                        "height": 240,
                    },
                    "stereo": {"baseline_m": baseline, "rectified": True, "depth_range_m": [0.25, 0.8]},
                }
            )
        )
    (run / "frames.jsonl").write_text("\n".join(lines) + "\n")
    (run / "manifest.json").write_text(json.dumps({"status": "complete"}))
    index = process_stereo_run(run, None)
    assert index["count"] == 1
    products = run / "products"
    cloud = read_ply(products / "stereo_7.ply")
    assert cloud.colors is not None and len(cloud.points) > 10000
    # filled output: everything lies on the plane except the smeared left border
    assert np.median(cloud.points[:, 2]) == pytest.approx(focal * baseline / d, rel=0.01)
    assert cv2.imread(str(products / "stereo_7_disparity.png")) is not None
    raw = read_ply(products / "stereo_7_raw.ply")
    assert 0.3 * len(cloud.points) < len(raw.points) < len(cloud.points)
    assert json.loads((products / "stereo.json").read_text())["pairs"][0]["trigger_id"] == 7


def test_process_stereo_run_without_geometry_fails(tmp_path):
    run = tmp_path / "r"
    (run / "frames").mkdir(parents=True)
    left, right = _textured_plane_pair(20)
    for stream, image in (("left", left), ("right", right)):
        cv2.imwrite(str(run / "frames" / f"{stream}.png"), image)
    (run / "frames.jsonl").write_text(
        "\n".join(
            json.dumps({"camera": "c", "stream": s, "trigger_id": 1, "step": 0, "file": f"frames/{s}.png"})
            for s in ("left", "right")
        )
    )
    (run / "manifest.json").write_text("{}")
    with pytest.raises(ReconstructionError, match="baseline"):
        process_stereo_run(run, None)


def test_calibrated_pair_lands_on_the_chessboard_plane(shared_data):
    """Real pairs through calibration, rectification, SGBM and Q: the cloud inside the board's outline
    lies on the plane of the triangulated corners (views where SGBM is not fooled by the repeating
    squares)."""
    from host.calibration import BoardSpec, calibrate_stereo, detect_board
    from host.cloud import fit_plane_ransac
    from host.stereo import rectify_pair

    folder = shared_data / "opencv_stereo_calib"
    numbers = [f"{i:02d}" for i in [*range(1, 10), *range(11, 15)]]
    spec = BoardSpec("chessboard", 9, 6, 0.025)
    calibration = calibrate_stereo(
        [(n, folder / f"left{n}.jpg", folder / f"right{n}.jpg") for n in numbers], spec, progress=False
    )
    q = np.array(calibration["Q"])
    for number in ("02", "03", "05"):
        left, right = (
            cv2.imread(str(folder / f"left{number}.jpg")),
            cv2.imread(str(folder / f"right{number}.jpg")),
        )
        products = reconstruct_pair(
            left,
            right,
            calibration=calibration,
            match_depth_range_m=(0.2, 1.5),
            depth_range_m=(0.1, 2.0),
            use_filled=False,
        )
        rect_left, rect_right = rectify_pair(left, right, calibration)
        left_view, right_view = detect_board(rect_left, spec), detect_board(rect_right, spec)
        disparity = left_view.image_points[:, 0] - right_view.image_points[:, 0]
        homogeneous = np.column_stack([left_view.image_points, disparity, np.ones(len(disparity))]) @ q.T
        normal, d, _ = fit_plane_ransac(homogeneous[:, :3] / homogeneous[:, 3:], 0.002, 100, 0)
        outline = cv2.convexHull(left_view.image_points.astype(np.float32)).reshape(-1, 2)
        board = np.zeros(rect_left.shape[:2], np.uint8)
        cv2.fillConvexPoly(board, np.rint(outline).astype(np.int32), 1)
        on_board = board[products.pixels[:, 0], products.pixels[:, 1]].astype(bool)
        assert on_board.sum() > 0.4 * board.sum()
        assert np.median(np.abs(products.points[on_board] @ normal + d)) < 0.002
