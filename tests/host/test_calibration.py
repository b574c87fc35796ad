"""Calibration against the OpenCV stereo chessboard set and a synthetic ChArUco board."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from agent.errors import ReconstructionError, StorageError
from host.calibration import (
    BoardSpec,
    calibrate_camera,
    calibrate_stereo,
    detect_board,
    load_calibration,
    main_calibrate,
    rectification_maps,
    save_calibration,
)

NUMBERS = [f"{i:02d}" for i in [*range(1, 10), *range(11, 15)]]
CHESSBOARD = BoardSpec("chessboard", 9, 6, 0.025)


@pytest.fixture(scope="module")
def stereo_set(shared_data):
    folder = shared_data / "opencv_stereo_calib"
    return [(n, folder / f"left{n}.jpg", folder / f"right{n}.jpg") for n in NUMBERS]


@pytest.fixture(scope="module")
def stereo_calibration(stereo_set):
    return calibrate_stereo(stereo_set, CHESSBOARD, progress=False)


def test_mono_calibration_rms(stereo_set):
    for side in (1, 2):
        calibration = calibrate_camera([(v[0], v[side]) for v in stereo_set], CHESSBOARD, progress=False)
        assert calibration["rms_px"] <= 0.5
        assert calibration["views_used"] >= 11
        assert len(calibration["per_view_rms_px"]) == calibration["views_used"]
        fx, fy = calibration["K"][0][0], calibration["K"][1][1]
        assert 520 < fx < 550 and abs(fx - fy) < 3  # OpenCV's own left result: fx = fy = 535.9


def test_stereo_calibration_rms_and_baseline(stereo_calibration):
    assert stereo_calibration["rms_px"] <= 0.5
    assert stereo_calibration["left"]["rms_px"] <= 0.5 and stereo_calibration["right"]["rms_px"] <= 0.5
    assert abs(stereo_calibration["baseline_m"] - 0.0836) <= 0.01 * 0.0836
    # the right camera sits to the right of the left one: x_right = R x_left + T with T_x < 0
    assert stereo_calibration["T"][0] < 0
    q = np.array(stereo_calibration["Q"])
    assert abs(1.0 / abs(q[3, 2]) - stereo_calibration["baseline_m"]) < 1e-3


def test_rectified_corners_share_rows(stereo_set, stereo_calibration):
    left_x, left_y, right_x, right_y = rectification_maps(stereo_calibration)
    row_errors = []
    for _, left_path, right_path in stereo_set[:5]:
        left = cv2.remap(cv2.imread(str(left_path), 0), left_x, left_y, cv2.INTER_LINEAR)
        right = cv2.remap(cv2.imread(str(right_path), 0), right_x, right_y, cv2.INTER_LINEAR)
        left_view, right_view = detect_board(left, CHESSBOARD), detect_board(right, CHESSBOARD)
        if left_view is None or right_view is None:
            continue
        row_errors.append(left_view.image_points[:, 1] - right_view.image_points[:, 1])
        # positive disparity: the corner appears further left in the right image
        assert np.all(left_view.image_points[:, 0] > right_view.image_points[:, 0])
    assert len(row_errors) >= 3
    assert np.sqrt(np.mean(np.concatenate(row_errors) ** 2)) < 0.5


def test_save_and_load_round_trip(tmp_path, stereo_calibration):
    path = save_calibration(stereo_calibration, tmp_path / "cal.json")
    loaded = load_calibration(path)
    assert loaded["baseline_m"] == pytest.approx(stereo_calibration["baseline_m"])
    assert np.allclose(loaded["P2"], stereo_calibration["P2"])
    assert "_views" not in loaded["left"]


def test_load_rejects_bad_files(tmp_path):
    (tmp_path / "a.json").write_text("{not json")
    with pytest.raises(StorageError, match="cannot read"):
        load_calibration(tmp_path / "a.json")
    (tmp_path / "b.json").write_text(json.dumps({"schema": "phenorig.stereo_calibration/1", "K": []}))
    with pytest.raises(StorageError, match="lacks"):
        load_calibration(tmp_path / "b.json")


def test_views_without_board_are_rejected_and_too_few_fail(stereo_set):
    blank = np.full((480, 640), 128, np.uint8)
    views = [(v[0], v[1]) for v in stereo_set[:4]] + [("blank", blank)]
    calibration = calibrate_camera(views, CHESSBOARD, progress=False)
    assert calibration["rejected_views"]["blank"] == "board not found"
    with pytest.raises(ReconstructionError):
        calibrate_camera([("blank", blank)] * 4, CHESSBOARD, progress=False)


def test_cli_writes_json_and_picture(tmp_path, shared_data):
    folder = shared_data / "opencv_stereo_calib"
    out = tmp_path / "stereo.json"
    code = main_calibrate(
        ["--left", str(folder / "left0*.jpg"), "--right", str(folder / "right0*.jpg"), "--out", str(out)]
    )
    assert code == 0
    assert load_calibration(out)["views_used"] >= 7
    assert cv2.imread(str(out.with_suffix(".png"))) is not None


def _render_charuco_views(
    spec: BoardSpec,
    camera_matrix: np.ndarray,
    size=(800, 600),
    count=10,
    seed=0,
    camera_offset_m: float = 0.0,
):
    """The board's own generateImage, warped by the homography of known camera poses; a camera
    ``camera_offset_m`` to the right sees the same poses (x_cam = x_left - offset)."""
    pixels_per_m = 8000.0
    board_w, board_h = spec.columns * spec.square_m, spec.rows * spec.square_m
    texture = spec.charuco_board().generateImage(
        (int(board_w * pixels_per_m), int(board_h * pixels_per_m)), marginSize=0, borderBits=1
    )
    texture = cv2.GaussianBlur(texture, (0, 0), 3.0)  # anti-alias before the ~6x minification
    rng = np.random.default_rng(seed)
    views = []
    for i in range(count):
        angles = np.radians(rng.uniform(-30, 30, 3) * [1, 1, 0.5])
        rotation, _ = cv2.Rodrigues(angles)
        translation = np.array([rng.uniform(-0.04, 0.04), rng.uniform(-0.03, 0.03), rng.uniform(0.45, 0.6)])
        translation[0] -= camera_offset_m
        # board pixel (u, v) -> board metres centred on the board -> camera -> image
        to_board = np.array(
            [[1 / pixels_per_m, 0, -board_w / 2], [0, 1 / pixels_per_m, -board_h / 2], [0, 0, 1]]
        )
        homography = camera_matrix @ np.column_stack([rotation[:, 0], rotation[:, 1], translation]) @ to_board
        image = cv2.warpPerspective(
            texture, homography, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=160
        )
        noisy = image.astype(np.float32) + rng.normal(0, 2.0, image.shape)
        views.append((f"view{i}", np.clip(noisy, 0, 255).astype(np.uint8)))
    return views


def test_charuco_calibration_recovers_synthetic_camera():
    spec = BoardSpec("charuco", 7, 5, 0.04, 0.03, "DICT_5X5_100")
    truth = np.array([[700.0, 0, 410.0], [0, 700.0, 295.0], [0, 0, 1]])
    views = _render_charuco_views(spec, truth)
    calibration = calibrate_camera(
        views, spec, flags=cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K3, progress=False
    )
    camera_matrix = np.array(calibration["K"])
    assert calibration["views_used"] >= 8
    assert calibration["rms_px"] < 0.3
    assert abs(camera_matrix[0, 0] - 700) < 3.5 and abs(camera_matrix[1, 1] - 700) < 3.5
    assert abs(camera_matrix[0, 2] - 410) < 3 and abs(camera_matrix[1, 2] - 295) < 3
    assert np.abs(calibration["dist"][:2]).max() < 0.05


def test_rectified_q_gives_metric_corner_spacing(stereo_set, stereo_calibration):
    """Corners found in the rectified pair, reprojected with Q: neighbours lie 25 mm apart."""
    from host.stereo import rectify_pair

    q = np.array(stereo_calibration["Q"])
    spacings = []
    for _, left_path, right_path in stereo_set[:4]:
        left, right = rectify_pair(
            cv2.imread(str(left_path)), cv2.imread(str(right_path)), stereo_calibration
        )
        left_view, right_view = detect_board(left, CHESSBOARD), detect_board(right, CHESSBOARD)
        if left_view is None or right_view is None:
            continue
        disparity = left_view.image_points[:, 0] - right_view.image_points[:, 0]
        homogeneous = np.column_stack([left_view.image_points, disparity, np.ones(len(disparity))]) @ q.T
        points = (homogeneous[:, :3] / homogeneous[:, 3:]).reshape(6, 9, 3)
        spacings.append(np.linalg.norm(np.diff(points, axis=1), axis=2).ravel())
    assert len(spacings) >= 3
    assert np.median(np.concatenate(spacings)) == pytest.approx(0.025, rel=0.01)


def test_charuco_stereo_calibration_recovers_baseline():
    """The same board poses seen by two synthetic cameras 60 mm apart (partial views allowed: pairs
    use the corners both cameras found)."""
    spec = BoardSpec("charuco", 7, 5, 0.04, 0.03, "DICT_5X5_100")
    truth = np.array([[700.0, 0, 400.0], [0, 700.0, 300.0], [0, 0, 1]])
    left_views = _render_charuco_views(spec, truth, count=10, seed=5)
    right_views = _render_charuco_views(spec, truth, count=10, seed=5, camera_offset_m=0.06)
    pairs = [(name, left, right) for (name, left), (_, right) in zip(left_views, right_views, strict=True)]
    calibration = calibrate_stereo(
        pairs, spec, flags=cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K3, progress=False
    )
    assert calibration["baseline_m"] == pytest.approx(0.06, rel=0.01)
    assert calibration["rms_px"] < 0.3
    np.testing.assert_allclose(calibration["R"], np.eye(3), atol=0.005)
