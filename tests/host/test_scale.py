"""Scale without a camera pose (host.scale): printed ArUco markers warped into views of known cameras,
the turntable axis of a camera sweep, the pot prior on a frustum, the simulated potted plant recorded
without camera_pose and scaled by its pot or by markers composed onto the table, and the refusal of a
run that offers no source of scale."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from agent.drivers.sim.scene import default_camera_for, look_at
from agent.errors import PlanError, ReconstructionError
from host.masks import MaskConfig, object_mask
from host.scale import (
    ScalePrior,
    parse_scale_prior,
    scale_from_markers,
    scale_from_object_prior,
    turntable_axis_from_centres,
)
from host.sfm import camera_centre, turntable_cam_from_table
from host.turntable import TurntableOptions, process_turntable_run, write_simulated_run

# where the default scene's plant and pot hide the composed markers (its palette is known: a test
# composition, not a pipeline)
PLANT_OBJECT = MaskConfig(
    rules=("green",), open_radius=0, close_radius=1, keep_fraction=0.0, fill_holes=False
)
POT_OBJECT = MaskConfig(rules=("yellow",), min_b_star=15.0)
MARKER_M = 0.03
GAP_M = 0.012
K = np.array([[900.0, 0.0, 319.5], [0.0, 900.0, 239.5], [0.0, 0.0, 1.0]])


def _board_views(count: int = 8, elevation_deg: float = 45.0, distance: float = 0.35):
    """A 3x3 ArUco grid on the table plane (z = 0, centred) warped into a ring of cameras."""
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    board = cv2.aruco.GridBoard((3, 3), MARKER_M, GAP_M, dictionary)
    side_m = 3 * MARKER_M + 2 * GAP_M
    px_per_m = 8000.0
    margin_px = 80  # white quiet zone round the markers
    board_image = board.generateImage((round(side_m * px_per_m) + 2 * margin_px,) * 2, marginSize=margin_px)
    # board pixel (u, v) -> table metres (x right, y up the board, centred)
    to_metres = np.array(
        [
            [1 / px_per_m, 0, -(side_m / 2 + margin_px / px_per_m)],
            [0, -1 / px_per_m, side_m / 2 + margin_px / px_per_m],
            [0, 0, 1],
        ]
    )
    images, poses = {}, {}
    rng = np.random.default_rng(0)
    for i in range(count):
        azimuth = math.radians(360.0 * i / count + 7.0)
        el = math.radians(elevation_deg)
        eye = distance * np.array(
            [math.cos(el) * math.cos(azimuth), math.cos(el) * math.sin(azimuth), math.sin(el)]
        )
        pose = np.asarray(look_at(eye, (0.0, 0.0, 0.0)), dtype=np.float64)
        plane_to_image = K @ pose[:3, [0, 1, 3]]  # z = 0 points
        homography = plane_to_image @ to_metres
        view = cv2.warpPerspective(board_image, homography, (640, 480), flags=cv2.INTER_AREA, borderValue=200)
        noisy = np.clip(view.astype(np.float32) + rng.normal(0, 2.0, view.shape), 0, 255).astype(np.uint8)
        images[f"v{i}"] = cv2.cvtColor(noisy, cv2.COLOR_GRAY2RGB)
        poses[f"v{i}"] = pose
    return images, poses


def test_marker_scale_within_one_percent():
    images, poses = _board_views()
    model_units = 0.37  # the model is the world shrunk by this: cameras' translations scale with it
    model_poses = {}
    for name, pose in poses.items():
        scaled = pose.copy()
        scaled[:3, 3] *= model_units
        model_poses[name] = scaled
    estimate = scale_from_markers(images, model_poses, K, MARKER_M)
    assert estimate.scale == pytest.approx(1.0 / model_units, rel=0.01)
    assert len(estimate.details["markers"]) == 9
    assert estimate.spread < 0.01
    # the corners lie on the table plane (z = 0 in the model too)
    corners = np.concatenate(list(estimate.details["corners_model"].values()))
    assert np.abs(corners[:, 2]).max() * estimate.scale < 0.001


def test_marker_scale_refuses_when_no_marker_is_seen():
    blank = {f"v{i}": np.full((480, 640, 3), 200, np.uint8) for i in range(3)}
    poses = {name: np.eye(4) for name in blank}
    with pytest.raises(ReconstructionError, match="scale/markers"):
        scale_from_markers(blank, poses, K, MARKER_M)


def test_turntable_axis_from_centres_points_up():
    world_to_cam = np.asarray(look_at((0.0, -0.5, 0.3), (0.0, 0.0, 0.05)), dtype=np.float64)
    angles = np.arange(0.0, 360.0, 20.0)
    centres = np.array([camera_centre(turntable_cam_from_table(world_to_cam, a)) for a in angles])
    # any frame: rotate, shift and shrink the sweep
    rotation = cv2.Rodrigues(np.array([0.3, -0.2, 0.5]))[0]
    moved = 0.2 * centres @ rotation.T + np.array([1.0, 2.0, 3.0])
    axis = turntable_axis_from_centres(moved, angles)
    assert axis["axis"] @ (rotation @ [0.0, 0.0, 1.0]) == pytest.approx(1.0, abs=1e-9)
    assert axis["radius"] == pytest.approx(0.2 * 0.5, rel=1e-9)
    assert axis["rms_off_circle_rel"] < 1e-9


def test_pot_prior_scale_from_a_frustum_surface():
    # a pot of 0.12 m rim, 0.09 m foot, 0.10 m high, seen in model units 0.25 x metres, table at z = -0.4
    rng = np.random.default_rng(1)
    z = rng.uniform(0.0, 0.10, 20000)
    radius = 0.045 + (0.06 - 0.045) * z / 0.10
    phi = rng.uniform(0, 2 * math.pi, len(z))
    surface = 0.25 * np.column_stack([radius * np.cos(phi), radius * np.sin(phi), z]) + [0.0, 0.0, -0.4]
    estimate = scale_from_object_prior(surface, 0.12, 0.10)
    assert estimate.scale == pytest.approx(4.0, rel=0.01)
    assert estimate.details["table_z_model"] == pytest.approx(-0.4, abs=0.25 * 0.001)


def test_parse_scale_prior():
    prior = parse_scale_prior("pot=0.12x0.10,marker=0.03:DICT_5X5_50")
    assert prior == ScalePrior(0.12, 0.10, 0.03, "DICT_5X5_50")
    with pytest.raises(ValueError):
        parse_scale_prior("size=3")
    for bad, says in (
        ("pot=abc", "DIAMETERxHEIGHT"),
        ("marker=0.03:DICT_NOPE", "unknown ArUco dictionary"),
        ("pot=-0.1x0.1", "positive"),
    ):
        with pytest.raises(PlanError, match=says):
            parse_scale_prior(bad)


@pytest.mark.slow
def test_potted_plant_without_camera_pose_scaled_by_the_pot_prior(tmp_path):
    # half-size images, no camera_pose in the metadata: the rig comes from the matches and outlines,
    # the scale and the table plane from the pot's rim diameter and height
    run = write_simulated_run(tmp_path, "potted_plant", seed=0, views=24, image_scale=0.5, camera_pose=False)
    frames = [json.loads(line) for line in (run / "frames.jsonl").read_text().splitlines()]
    assert all("camera_pose" not in f for f in frames)
    truth = frames[0]["ground_truth"]
    prior = ScalePrior(pot_diameter_m=truth["pot"]["top_diameter_m"], pot_height_m=truth["pot"]["height_m"])
    summary = process_turntable_run(run, TurntableOptions(scale_prior=prior))
    traits = summary["traits"]
    assert summary["scale"]["source"] == "pot_prior" and summary["scale"]["relative_spread"] < 0.03
    assert traits["height_above_turntable_m"] == pytest.approx(
        truth["plant"]["height_above_turntable_m"], abs=0.003
    )
    assert traits["height_above_rim_m"] == pytest.approx(truth["plant"]["height_above_rim_m"], abs=0.003)
    assert traits["width_m"] == pytest.approx(truth["plant"]["width_m"], abs=0.015)


def _print_table_markers(run, length_m: float = MARKER_M, radius_m: float = 0.11) -> None:
    """Compose four ArUco markers lying on the turntable top into a simulated run's frames (test-only:
    warped with the true camera pose, hidden where the pot or plant is in front)."""
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    _, world_to_cam = default_camera_for("potted_plant")
    cell_px = 40
    for line in (run / "frames.jsonl").read_text().splitlines():
        frame = json.loads(line)
        k = frame["intrinsics"]
        matrix = np.array([[k["fx"], 0, k["cx"]], [0, k["fy"], k["cy"]], [0, 0, 1]])
        path = run / frame["file"]
        image = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
        in_front = object_mask(image, PLANT_OBJECT) | object_mask(image, POT_OBJECT)
        pose = turntable_cam_from_table(np.asarray(world_to_cam), frame["pose"]["turntable_deg"])
        for marker_id, azimuth in enumerate((0.0, 90.0, 180.0, 270.0)):
            marker = cv2.aruco.generateImageMarker(dictionary, marker_id, 6 * cell_px)  # 4x4 bits + border
            tile = cv2.copyMakeBorder(
                marker, cell_px, cell_px, cell_px, cell_px, cv2.BORDER_CONSTANT, value=255
            )
            side_m = length_m * tile.shape[0] / (6 * cell_px)
            centre = radius_m * np.array([math.cos(math.radians(azimuth)), math.sin(math.radians(azimuth))])
            to_table = np.array(
                [
                    [side_m / tile.shape[0], 0, centre[0] - side_m / 2],
                    [0, -side_m / tile.shape[0], centre[1] + side_m / 2],
                    [0, 0, 1],
                ]
            )
            homography = matrix @ pose[:3, [0, 1, 3]] @ to_table
            size = (image.shape[1], image.shape[0])
            warped = cv2.warpPerspective(tile, homography, size, flags=cv2.INTER_AREA)
            cover = (
                cv2.warpPerspective(np.full_like(tile, 255), homography, size, flags=cv2.INTER_NEAREST) > 0
            )
            paint = cover & ~in_front
            image[paint] = (warped[paint, None] * 0.8).astype(np.uint8)  # paper under the light box
        cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))


@pytest.mark.slow
def test_potted_plant_without_camera_pose_scaled_by_table_markers(tmp_path):
    run = write_simulated_run(tmp_path, "potted_plant", seed=0, views=24, image_scale=0.5, camera_pose=False)
    _print_table_markers(run)
    truth = json.loads((run / "frames.jsonl").read_text().splitlines()[0])["ground_truth"]
    summary = process_turntable_run(run, TurntableOptions(scale_prior=ScalePrior(marker_length_m=MARKER_M)))
    scale = summary["scale"]
    assert scale["source"] == "markers" and len(scale["markers"]) == 4 and scale["relative_spread"] < 0.01
    # the rig puts the camera a nominal distance from the axis; the sim's camera is 0.6 m from it
    camera_to_axis_m = scale["scale"] * summary["sfm"]["turntable_rig"]["nominal_distance"]
    assert camera_to_axis_m == pytest.approx(0.6, rel=0.01)
    # the hull's own error comes on top of the scale's (the pot prior run above shows ~2 mm of it)
    assert summary["traits"]["height_above_turntable_m"] == pytest.approx(
        truth["plant"]["height_above_turntable_m"], abs=0.004
    )


@pytest.mark.slow
def test_run_without_pose_or_prior_is_refused_naming_what_is_missing(tmp_path):
    run = write_simulated_run(
        tmp_path, "tuber", seed=4, views=6, image_scale=0.25, run_id="no-pose", camera_pose=False
    )
    assert all(
        "camera_pose" not in json.loads(line) for line in (run / "frames.jsonl").read_text().splitlines()
    )
    with pytest.raises(ReconstructionError, match="turntable/scale") as error:
        process_turntable_run(run, TurntableOptions())
    message = str(error.value)
    assert "camera_pose" in message and "pot diameter" in message and "marker" in message


def test_scale_prior_from_the_run_manifest():
    from host.process import scale_prior_of

    assert scale_prior_of({"plan": {"scale_prior": "pot=0.12x0.1"}}) == ScalePrior(0.12, 0.1)
    assert scale_prior_of({"config": {"scale_prior": {"marker_length_m": 0.04}}}) == ScalePrior(
        marker_length_m=0.04
    )
    assert scale_prior_of({"plan": {"name": "turntable"}}) is None
