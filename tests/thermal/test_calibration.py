"""Thermal-to-colour calibration on a synthetic heated chessboard seen by both cameras."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from agent.drivers.sim.thermal import rotation_from_euler_deg, thermal_from_colour_matrix
from agent.errors import ReconstructionError
from host.calibration import BoardSpec
from host.thermal import FusionGeometry, calibrate_thermal, main_thermal

SPEC = BoardSpec(kind="chessboard", columns=9, rows=6, square_m=0.04)
TEXEL = 40  # texture pixels per square
LEFT_K = np.array([[1000.0, 0, 639.5], [0, 1000.0, 359.5], [0, 0, 1]])
THERMAL_K = np.array([[400.0, 0, 191.5], [0, 400.0, 143.5], [0, 0, 1]])
TRUE_T_FROM_L = thermal_from_colour_matrix((-0.065, 0.01, 0.0), (0.4, -0.6, 0.3))


def _board_texture() -> np.ndarray:
    """1 = white square, 0 = black, with a one-square white margin (10 x 7 squares inside)."""
    squares_x, squares_y = SPEC.columns + 1, SPEC.rows + 1
    tex = np.ones(((squares_y + 2) * TEXEL, (squares_x + 2) * TEXEL), np.float32)
    for j in range(squares_y):
        for i in range(squares_x):
            if (i + j) % 2 == 0:
                tex[(j + 1) * TEXEL : (j + 2) * TEXEL, (i + 1) * TEXEL : (i + 2) * TEXEL] = 0.0
    return cv2.GaussianBlur(tex, (0, 0), TEXEL / 12)


def _render(
    texture: np.ndarray, K: np.ndarray, board_to_cam: np.ndarray, size, background: float
) -> np.ndarray:
    # texture pixel -> board metres: the first inner corner (board origin) is 2 squares in
    sq = SPEC.square_m
    tex_to_board = np.array([[sq / TEXEL, 0, -2 * sq], [0, sq / TEXEL, -2 * sq], [0, 0, 1]])
    plane = np.column_stack([board_to_cam[:3, 0], board_to_cam[:3, 1], board_to_cam[:3, 3]])
    homography = K @ plane @ tex_to_board
    return cv2.warpPerspective(
        texture,
        homography,
        size,
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=background,
    )


def _views(count: int = 7):
    texture = _board_texture()
    rng = np.random.default_rng(5)
    centre_board = np.array([4 * SPEC.square_m, 2.5 * SPEC.square_m, 0.0])
    views = []
    for k in range(count):
        rot = rotation_from_euler_deg(*(float(v) for v in rng.uniform(-25, 25, 3)))
        centre = np.array([rng.uniform(-0.08, 0.04), rng.uniform(-0.05, 0.05), rng.uniform(0.7, 0.95)])
        board_to_left = np.eye(4)
        board_to_left[:3, :3] = rot
        board_to_left[:3, 3] = centre - rot @ centre_board
        grey = _render(texture, LEFT_K, board_to_left, (1280, 720), 0.8)
        left = np.repeat((grey * 220 + 20).astype(np.uint8)[..., None], 3, axis=2)
        # heated board: black squares cool (21 degC), white squares warm (34 degC), surroundings 24 degC
        warmth = _render(texture, THERMAL_K, TRUE_T_FROM_L @ board_to_left, (384, 288), -1.0)
        thermal = np.where(warmth < 0, 24.0, 21.0 + 13.0 * warmth).astype(np.float32)
        thermal += np.random.default_rng(k).normal(0, 0.05, thermal.shape).astype(np.float32)
        views.append((f"view{k}", left, thermal))
    return views


def test_thermal_calibration_recovers_intrinsics_and_mount():
    record = calibrate_thermal(_views(), SPEC, LEFT_K, np.zeros(5))
    K = np.array(record["K"])
    R, T = np.array(record["R"]), np.array(record["T"])
    angle = math.degrees(math.acos(np.clip((np.trace(R @ TRUE_T_FROM_L[:3, :3].T) - 1) / 2, -1, 1)))
    print(
        f"\nthermal calibration: fx {K[0, 0]:.2f} (true 400), stereo RMS {record['stereo_rms_px']:.3f} px, "
        f"rotation error {angle:.4f} deg, translation error "
        f"{np.linalg.norm(T - TRUE_T_FROM_L[:3, 3]) * 1000:.2f} mm, views {len(record['views_used'])}"
    )
    assert abs(K[0, 0] - 400) < 4 and abs(K[1, 2] - 143.5) < 3
    assert angle < 0.15
    assert np.linalg.norm(T - TRUE_T_FROM_L[:3, 3]) < 0.004
    assert record["stereo_rms_px"] < 0.5
    # the record plugs straight into the fusion geometry
    stereo = {
        "rectified": True,
        "image_size": [1280, 720],
        "fx": 1000.0,
        "cx": 639.5,
        "cy": 359.5,
        "baseline_m": 0.06,
    }
    geometry = FusionGeometry.from_calibrations(stereo, record)
    point = np.array([[0.05, -0.02, 0.9]])
    truth = TRUE_T_FROM_L[:3, :3] @ point[0] + TRUE_T_FROM_L[:3, 3]
    expected = THERMAL_K @ truth
    assert np.linalg.norm(geometry.project_to_thermal(point)[0] - expected[:2] / expected[2]) < 0.5


def test_thermal_calibration_needs_the_target_in_both_cameras():
    views = _views(4)
    blank = [(n, left, np.full_like(thermal, 24.0)) for n, left, thermal in views]
    with pytest.raises(ReconstructionError):
        calibrate_thermal(blank, SPEC, LEFT_K, np.zeros(5))


def test_calibrate_cli_saves_thermal_section_beside_stereo(tmp_path):
    views = _views(5)
    for name, left, thermal in views:
        cv2.imwrite(str(tmp_path / f"{name}_left.png"), cv2.cvtColor(left, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(tmp_path / f"{name}_thermal.tiff"), thermal)
    stereo = {
        "schema": "phenorig.stereo_calibration/1",
        "image_size": [1280, 720],
        "left": {"K": LEFT_K.tolist(), "dist": [0.0] * 5},
        "right": {"K": LEFT_K.tolist(), "dist": [0.0] * 5},
        "R": np.eye(3).tolist(),
        "T": [-0.06, 0, 0],
        "R1": np.eye(3).tolist(),
        "R2": np.eye(3).tolist(),
        "P1": [[1000, 0, 639.5, 0], [0, 1000, 359.5, 0], [0, 0, 1, 0]],
        "P2": [[1000, 0, 639.5, -60], [0, 1000, 359.5, 0], [0, 0, 1, 0]],
        "Q": np.eye(4).tolist(),
        "baseline_m": 0.06,
    }
    path = tmp_path / "stereo.json"
    path.write_text(json.dumps(stereo))
    code = main_thermal(
        [
            "calibrate",
            "--stereo",
            str(path),
            "--left",
            str(tmp_path / "*_left.png"),
            "--thermal",
            str(tmp_path / "*_thermal.tiff"),
            "--columns",
            "9",
            "--rows",
            "6",
            "--square-m",
            "0.04",
        ]
    )
    assert code == 0
    saved = json.loads(path.read_text())
    assert saved["thermal"]["schema"] == "phenorig.thermal_calibration/1"
    assert abs(saved["thermal"]["K"][0][0] - 400) < 4
