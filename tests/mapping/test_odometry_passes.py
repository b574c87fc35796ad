"""The trajectory's own check (host.mapping.trajectory_checks): the outbound and return passes see the same
stems from opposite sides; keyframes at the true poses agree, a pass moved off the truth is caught with
about the offset it was moved by, too few stems are no verdict; and the tracker's tracking images sample
colour and depth at the same pixel centres."""

from __future__ import annotations

import numpy as np
import pytest

from agent.drivers.sim.camera import depth_to_mm
from agent.drivers.sim.greenhouse import GreenhouseScene, d435i_camera
from host.mapping.odometry import Keyframe, subsample_colour
from host.mapping.trajectory_checks import PassCheckOptions, pass_consistency

STRAIGHT_STEP_S = 0.33  # 10 cm between keyframes at 0.3 m/s, as the tracker makes them


@pytest.fixture(scope="module")
def row_keyframes():
    """Keyframes at the true poses along both straights of a 3 m row's loop (320x240, world = row frame)."""
    scene = GreenhouseScene(5, row_length_m=3.0)
    cam = d435i_camera(320, 240)
    K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]])
    keyframes = []
    for i, t in enumerate(np.arange(3.0, scene.duration_s(), STRAIGHT_STEP_S)):
        pose = scene.motion.cam_to_world(t)
        if abs(pose[1, 2]) < 0.9:  # turning round an end: the check ignores these anyway
            continue
        scene.at_time(t)
        r = scene.render(cam, np.linalg.inv(pose))
        keyframes.append(Keyframe(i, t, pose, r.color, depth_to_mm(r.depth, 0.1, 10.0), 0.0))
    return scene, K, keyframes


def _moved(keyframes, side_sign: float, move: np.ndarray) -> list[Keyframe]:
    """The keyframes of one side of the row moved by ``move`` (4x4, applied in the row frame)."""
    out = []
    for k in keyframes:
        pose = move @ k.pose if np.sign(k.pose[1, 3]) == side_sign else k.pose
        out.append(Keyframe(k.index, k.t_s, pose, k.color, k.depth_mm, 0.0))
    return out


def test_true_poses_pass_with_a_small_estimate(row_keyframes):
    scene, K, kfs = row_keyframes
    check = pass_consistency(kfs, K, np.eye(4))
    assert check["passed"], check
    assert check["matched_stems"] >= min(4, len(scene.plants) - 1)
    assert check["outbound_keyframes"] > 10 and check["return_keyframes"] > 10
    assert check["half_offset_m"] < 0.012  # the stems' own thickness seen from both sides, ~1 cm apart


@pytest.mark.parametrize("shift", [(0.08, 0.0), (0.0, 0.07), (0.05, 0.05)])
def test_a_pass_moved_off_the_truth_is_caught_with_its_offset(row_keyframes, shift):
    _scene, K, kfs = row_keyframes
    move = np.eye(4)
    move[:2, 3] = shift
    check = pass_consistency(_moved(kfs, 1.0, move), K, np.eye(4))
    assert not check["passed"] and "not consistent" in check["why"]
    assert check["half_offset_m"] == pytest.approx(np.hypot(*shift) / 2, abs=0.012)


def test_a_pass_turned_off_the_truth_is_caught(row_keyframes):
    """Yaw drift: one pass turned by 3 deg about the row's start (its far end then 16 cm off)."""
    _scene, K, kfs = row_keyframes
    a = np.radians(3.0)
    move = np.eye(4)
    move[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    check = pass_consistency(_moved(kfs, -1.0, move), K, np.eye(4))
    assert not check["passed"]
    assert check["offset_across_m"]["rms"] > 0.05 > check["offset_along_m"]["rms"]


def test_too_few_stems_is_no_verdict_and_one_pass_is_not_checked(row_keyframes):
    _scene, K, kfs = row_keyframes
    start = [k for k in kfs if k.pose[0, 3] < 0.3]  # both passes, but only the first stem between them
    check = pass_consistency(start, K, np.eye(4))
    assert not check["passed"] and check["matched_stems"] < 4 and "cannot be checked" in check["why"]
    one_side = pass_consistency([k for k in kfs if k.pose[1, 3] < 0], K, np.eye(4), PassCheckOptions())
    assert one_side["passed"] and not one_side["applicable"] and one_side["return_keyframes"] == 0


def test_tracking_colour_is_sampled_at_the_depth_pixel_centres():
    """A 2x subsampled ramp: tracking pixel j of the depth is full pixel 2j + 1, so must the colour be."""
    ramp = np.tile(np.arange(64, dtype=np.uint8)[None, :, None], (8, 1, 3)) * 3
    small = subsample_colour(ramp, 2)
    assert small.shape == (4, 32, 3)
    assert np.array_equal(small[2, 1:-1, 0], ramp[0, 3:-2:2, 0])  # the value at 2j + 1, not 2j + 0.5
    odd = subsample_colour(ramp, 3)
    assert np.array_equal(odd[1, 1:-1, 0], ramp[0, 4:-3:3, 0][: odd.shape[1] - 2])
