"""host.sfm.held_focal: the focal length the views ask for with the cameras held at their commanded
poses; and a posed run whose free model contradicts its priors rebuilt on them, not refused."""

from __future__ import annotations

import math

import cv2  # noqa: F401  (before pycolmap, see host.sfm)
import numpy as np
import pycolmap
import pytest

from agent.errors import ReconstructionError
from host.sfm import Intrinsics, SfmOptions, load_middlebury_cameras, run_sfm, turntable_cam_from_table
from host.sfm.held_focal import HeldPoseFocal, held_pose_focal_of_model

FOCAL, WIDTH, HEIGHT = 1000.0, 1280, 720


def _ring_model(given_focal: float, views: int = 24, seed: int = 5) -> pycolmap.Reconstruction:
    """A tuber-sized cloud (8 x 5 x 4 cm) seen by a ring of cameras 0.37 m away, 30 deg above the
    table, its observations projected with FOCAL (plus 0.2 px noise), the camera given ``given_focal``
    and the points triangulated on the true poses."""
    rng = np.random.default_rng(seed)
    points = rng.uniform([-0.04, -0.025, 0.0], [0.04, 0.025, 0.04], size=(300, 3))
    elevation = math.radians(30.0)
    forward = np.array([0.0, math.cos(elevation), -math.sin(elevation)])  # looking at the axis
    right = np.array([1.0, 0.0, 0.0])
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    centre = np.array([0.0, 0.0, 0.02]) - 0.37 * forward
    at_zero = np.eye(4)
    at_zero[:3, :3] = rotation
    at_zero[:3, 3] = -rotation @ centre
    k_true = np.array([[FOCAL, 0, WIDTH / 2], [0, FOCAL, HEIGHT / 2], [0, 0, 1]])
    model = pycolmap.Reconstruction()
    camera = pycolmap.Camera.create_from_model_name(1, "PINHOLE", given_focal, WIDTH, HEIGHT)
    camera.params = [given_focal, given_focal, WIDTH / 2, HEIGHT / 2]
    model.add_camera_with_trivial_rig(camera)
    for index in range(views):
        pose = turntable_cam_from_table(at_zero, 360.0 * index / views)
        cam = points @ pose[:3, :3].T + pose[:3, 3]
        uv = (cam @ k_true.T)[:, :2] / cam[:, 2:3] + rng.normal(0.0, 0.2, (len(points), 2))
        image = pycolmap.Image(
            name=f"v{index}.png",
            camera_id=1,
            image_id=index + 1,
            points2D=pycolmap.Point2DList([pycolmap.Point2D(p) for p in uv]),
        )
        model.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pose[:3, :]))
    for p, point in enumerate(points):
        track = pycolmap.Track()
        for index in range(views):
            if index % 3 == p % 3:  # each point seen by a third of the ring, as on a turntable
                track.add_element(index + 1, p)
        # start from a point scaled as the given focal length puts it (what triangulation would do)
        start = point * np.array([FOCAL / given_focal, FOCAL / given_focal, 1.0])
        model.add_point3D(start, track)
    pycolmap.bundle_adjustment(model, _points_only())
    model.update_point_3d_errors()
    return model


def _points_only() -> pycolmap.BundleAdjustmentOptions:
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = False
    options.refine_principal_point = False
    options.refine_extra_params = False
    options.refine_rig_from_world = False
    options.print_summary = False
    return options


@pytest.mark.parametrize("factor", [1.0, 0.7, 1.3])
def test_the_views_on_held_poses_ask_for_the_true_focal_length(factor):
    # a wrong calibration still triangulates on the held poses (points at sub-pixel error), but the
    # focal length the points and the poses settle on is the true one
    held = held_pose_focal_of_model(_ring_model(FOCAL * factor), SfmOptions())
    assert held.points == 300
    assert held.ratio * factor == pytest.approx(1.0, abs=0.005)


def test_too_few_points_on_the_poses_leave_the_focal_unchecked():
    model = _ring_model(FOCAL)
    for point_id in list(model.points3D)[:260]:
        model.delete_point3D(point_id)
    held = held_pose_focal_of_model(model, SfmOptions(min_points=50))
    assert math.isnan(held.ratio) and held.points == 40


# The temple's views on its listed poses agree on a focal length 2.7 % below the listed one (held-pose
# ratio 0.9733 on all 16 views, 0.9722 on these 8; their reprojection error 0.246 -> 0.195 px with
# it; listed x 0.97 reads 1.0034): the listed poses and focal length disagree by more than the 1 %
# the check allows, so the tests take that focal length as the calibration
AGREED = 0.973


@pytest.fixture(scope="module")
def temple(shared_data):
    folder = shared_data / "middlebury_multiview" / "templeSparseRing"
    calibrations, truth = load_middlebury_cameras(folder / "templeSR_par.txt")
    names = sorted(truth)[:8]
    k = calibrations[names[0]]
    agreed = Intrinsics(k[0, 0] * AGREED, k[1, 1] * AGREED, k[0, 2], k[1, 2], 640, 480)
    return folder, names, agreed, truth


def _bent(monkeypatch):
    """The free model judged complete but off its priors (what a weakly textured tuber ring does)."""
    from host.sfm import pipeline

    real = pipeline._model_problem

    def bent(model, names, prior_centres, options):
        problem, contradicts = real(model, names, prior_centres, options)
        if model is not None and prior_centres:
            return "the 8 freely registered cameras are off the pose priors by 40 mm rms", True
        return problem, contradicts

    monkeypatch.setattr(pipeline, "_model_problem", bent)


def test_a_free_model_off_its_commanded_poses_is_rebuilt_on_them_when_the_views_confirm_them(
    temple, monkeypatch
):
    folder, names, intrinsics, truth = temple
    _bent(monkeypatch)
    result = run_sfm(folder, names, intrinsics, prior_poses={n: truth[n] for n in names})
    for name in names:  # on the commanded poses, not the bent ones
        assert np.allclose(result.cam_from_world[name], truth[name], atol=1e-6)
    assert any("free SfM rejected" in n for n in result.notes)
    assert result.quality == []
    assert abs(result.held_pose_focal["focal_ratio"] - 1.0) < 0.01


def test_a_free_model_off_its_commanded_poses_with_a_wrong_focal_length_is_refused(temple, monkeypatch):
    folder, names, intrinsics, truth = temple
    _bent(monkeypatch)
    wrong = Intrinsics(intrinsics.fx * 0.7, intrinsics.fy * 0.7, intrinsics.cx, intrinsics.cy, 640, 480)
    with pytest.raises(ReconstructionError, match="sfm/intrinsics: with the cameras held at their commanded"):
        run_sfm(folder, names, wrong, prior_poses={n: truth[n] for n in names})


def test_a_calibration_a_few_percent_off_is_flagged_not_refused(temple):
    # the temple's listed focal length, 2.7 % off the one its views agree on: within the refusal's 25 %,
    # but a hull carved on the commanded poses would scale with it
    folder, names, intrinsics, truth = temple
    listed = Intrinsics(
        intrinsics.fx / AGREED, intrinsics.fy / AGREED, intrinsics.cx, intrinsics.cy, 640, 480
    )
    result = run_sfm(folder, names, listed, prior_poses={n: truth[n] for n in names})
    assert result.held_pose_focal["focal_ratio"] == pytest.approx(AGREED, abs=0.005)
    assert any(q.startswith("intrinsics: with the cameras held") for q in result.quality)


def test_a_focal_length_the_views_fix_loosely_is_judged_by_its_least_error(temple, monkeypatch):
    # a posed 16-view tuber at 0.4x (tracks of 2-4 views): the held adjustment read 0.674x at 0.246 px
    # against 0.248 px at the calibrated focal length (significance 22.5): +-6.9 %, so at the least
    # 19 % off: flagged, not refused (the ratio alone had refused a run whose calibration is right);
    # 0.7x intrinsics on a 24-view tuber at 0.5x read 1.401x +-5.7 %: at least 29 % off, refused
    from host.sfm import pipeline

    loose = HeldPoseFocal(ratio=0.674, points=208, dropped=9, reprojection_px=0.248, significance=22.5)
    assert loose.precision == pytest.approx(0.0687, abs=1e-3)
    assert loose.least_error == pytest.approx(0.326 - 2 * 0.0687, abs=2e-3)
    wrong = HeldPoseFocal(1.40091, 862, 14, 0.2349, significance=49.54)
    assert wrong.least_error > 0.25
    assert HeldPoseFocal(1.0, 300, 0, 0.2, significance=0.0).precision == 0.0
    assert HeldPoseFocal(1.03, 300, 0, 0.2, significance=1.0).least_error == 0.0  # 3 % +- 3 %
    assert math.isnan(HeldPoseFocal(math.nan, 10, 0, math.inf).least_error)
    folder, names, intrinsics, truth = temple
    for held, flagged in ((loose, True), (HeldPoseFocal(1.03, 300, 0, 0.2, significance=1.0), False)):
        monkeypatch.setattr(pipeline, "held_pose_focal", lambda *args, held=held, **kwargs: held)
        monkeypatch.setattr(pipeline, "held_pose_focal_of_model", lambda *args, held=held, **kwargs: held)
        result = run_sfm(folder, names, intrinsics, prior_poses={n: truth[n] for n in names})
        assert any(q.startswith("intrinsics: with the cameras held") for q in result.quality) == flagged
        assert any("the calibration is not checked" in n for n in result.notes) == (not flagged)
    monkeypatch.setattr(pipeline, "held_pose_focal", lambda *args, **kwargs: wrong)
    monkeypatch.setattr(pipeline, "held_pose_focal_of_model", lambda *args, **kwargs: wrong)
    with pytest.raises(ReconstructionError, match=r"1\.401x \(\+-5\.7%\)"):
        run_sfm(folder, names, intrinsics, prior_poses={n: truth[n] for n in names})
