"""The rig of a pose-less turntable sweep adjusted on its tracks (host.sfm.rig_adjust): synthetic
tracks of a known rig, a start a degree off, wrong matches among them."""

from __future__ import annotations

import math

import cv2  # noqa: F401  (before pycolmap, see host.sfm)
import numpy as np
import pycolmap

from host.scale import TurntableRig, rig_from_params, rig_params
from host.sfm import turntable_cam_from_table
from host.sfm.rig_adjust import RigTracks, adjust_rig, model_on_adjusted_rig, rig_tracks

MATRIX = np.array([[1000.0, 0.0, 640.5], [0.0, 1000.0, 360.5], [0.0, 0.0, 1.0]])
DISTANCE = 0.5
ANGLES = np.arange(24) * 15.0


def _true_params() -> np.ndarray:
    """A camera 20 deg above the table looking at the axis, a little rolled."""
    pose = np.eye(4)
    elevation = math.radians(20.0)
    up = np.array([0.02, -math.cos(elevation), -math.sin(elevation)])
    up /= np.linalg.norm(up)
    towards_axis = np.array([0.0, 0.0, 1.0]) - up[2] * up
    towards_axis /= np.linalg.norm(towards_axis)
    pose[:3, :3] = np.column_stack([np.cross(towards_axis, up), towards_axis, up])
    pose[:3, 3] = towards_axis * DISTANCE
    return rig_params(pose)


def _observe(params, points, rng, noise_px=0.3, wrong_share=0.0):
    """Every point in each view that sees it in front, as observations (angles in radians)."""
    pose0 = rig_from_params(params, DISTANCE)
    angles, index, pixels = [], [], []
    for angle in ANGLES:
        pose = turntable_cam_from_table(pose0, angle)
        cam = points @ pose[:3, :3].T + pose[:3, 3]
        facing = (points[:, :2] @ camera_xy(pose)) > -0.02  # the near side only
        for k in np.flatnonzero(facing & (cam[:, 2] > 0)):
            uv = MATRIX[:2, :2] @ (cam[k, :2] / cam[k, 2]) + MATRIX[:2, 2]
            angles.append(math.radians(angle))
            index.append(k)
            pixels.append(uv + rng.normal(0, noise_px, 2))
    pixels = np.array(pixels)
    wrong = rng.random(len(pixels)) < wrong_share
    pixels[wrong] += rng.uniform(-40, 40, (int(wrong.sum()), 2))
    return np.array(angles), np.array(index), pixels


def camera_xy(pose: np.ndarray) -> np.ndarray:
    """Horizontal direction from the axis to the camera centre in the table frame."""
    centre = -pose[:3, :3].T @ pose[:3, 3]
    return centre[:2] / np.linalg.norm(centre[:2])


def _triangulated(params, angles, index, pixels, count) -> np.ndarray:
    from host.scale import triangulate_views

    pose0 = rig_from_params(params, DISTANCE)
    poses = [turntable_cam_from_table(pose0, math.degrees(a)) for a in angles]
    out = np.zeros((count, 3))
    for k in range(count):
        rows = np.flatnonzero(index == k)
        out[k] = triangulate_views(pixels[rows], [poses[r] for r in rows], MATRIX)
    return out


def _axis_error_deg(params, truth) -> float:
    u = rig_from_params(params, DISTANCE)[:3, 2]
    v = rig_from_params(truth, DISTANCE)[:3, 2]
    return math.degrees(math.acos(float(np.clip(u @ v, -1.0, 1.0))))


def _scene(seed: int, count: int = 300):
    rng = np.random.default_rng(seed)
    # a plant's worth of points round the axis, below the camera (origin at the camera's height)
    points = np.column_stack(
        [rng.uniform(-0.1, 0.1, count), rng.uniform(-0.1, 0.1, count), rng.uniform(-0.35, -0.05, count)]
    )
    return rng, points


def test_adjusted_rig_recovers_the_axis_from_a_degree_off_with_wrong_matches():
    truth = _true_params()
    rng, points = _scene(1)
    angles, index, pixels = _observe(truth, points, rng, wrong_share=0.1)
    start = truth + np.radians([1.0, -0.7, 0.8])
    # as the pipeline hands them over: the points triangulated on the start rig
    tracks = RigTracks(angles, index, pixels, _triangulated(start, angles, index, pixels, len(points)))
    assert _axis_error_deg(start, truth) > 0.8
    params, figures = adjust_rig(start, DISTANCE, tracks, MATRIX)
    assert _axis_error_deg(params, truth) < 0.05
    assert abs(math.remainder(params[2] - truth[2], 2 * math.pi)) < math.radians(0.1)
    assert figures["rms_after_px"] < 0.6 < figures["rms_before_px"]
    assert figures["within_2px_after"] > 0.85


def test_model_on_adjusted_rig_triangulates_again_on_the_adjusted_rig():
    """Through a pycolmap model: its tracks are read back (rig_tracks), the rig adjusted and the
    model built again on it; the figures say what the adjustment did."""
    truth = _true_params()
    rng, points = _scene(2, count=150)
    angles, index, pixels = _observe(truth, points, rng)
    names = {a: f"view{i:02d}.png" for i, a in enumerate(ANGLES)}
    angles_deg = {name: float(a) for a, name in names.items()}
    built = []

    def triangulate(rig):
        model = _model(rig, angles, index, pixels, names)
        built.append(rig)
        return model

    start_pose = rig_from_params(truth + np.radians([0.8, 0.5, -0.6]), DISTANCE)
    start = TurntableRig(start_pose, start_pose[:3, 2].copy(), DISTANCE, 0.5, 1000, 40)
    rig, model, figures = model_on_adjusted_rig(start, triangulate, angles_deg)
    assert rig.source == "tracks"
    assert len(built) >= 2 and model.num_points3D() == len(set(index.tolist()))
    assert _axis_error_deg(rig_params(rig.cam_from_table_at_zero), truth) < 0.05
    assert figures["rms_after_px"] < figures["rms_before_px"]
    tracks = rig_tracks(model, angles_deg)
    assert tracks.observations == len(index)


def _model(rig, angles, index, pixels, names) -> pycolmap.Reconstruction:
    """A pycolmap model of the observations on ``rig``'s poses, each point placed by DLT."""
    from host.scale import triangulate_views

    model = pycolmap.Reconstruction()
    camera = pycolmap.Camera(
        model="PINHOLE", width=1280, height=720, params=[1000.0, 1000.0, 640.5, 360.5], camera_id=1
    )
    model.add_camera_with_trivial_rig(camera)
    poses, rows_of = {}, {}
    for image_id, (angle_deg, name) in enumerate(sorted(names.items()), start=1):
        rows = np.flatnonzero(np.isclose(angles, math.radians(angle_deg)))
        rows_of[image_id] = rows
        pose = turntable_cam_from_table(rig.cam_from_table_at_zero, angle_deg)
        poses[image_id] = pose
        image = pycolmap.Image(
            name=name,
            camera_id=1,
            image_id=image_id,
            points2D=pycolmap.Point2DList([pycolmap.Point2D(p) for p in pixels[rows]]),
        )
        model.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pose[:3, :]))
    for k in sorted(set(index.tolist())):
        track = pycolmap.Track()
        seen, views = [], []
        for image_id, rows in rows_of.items():
            for slot in np.flatnonzero(index[rows] == k):
                track.add_element(image_id, int(slot))
                seen.append(pixels[rows[slot]])
                views.append(poses[image_id])
        model.add_point3D(triangulate_views(seen, views, MATRIX), track)
    return model
