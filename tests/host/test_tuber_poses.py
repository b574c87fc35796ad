"""host.tuber_poses: a posed tuber's hull takes the rig's commanded poses only where they explain the
tracks as well as the free model's poses (synthetic ring of views round a tuber-sized blob)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from agent.drivers.sim.render import look_at
from host.sfm import turntable_cam_from_table
from host.tuber_poses import TrackMargin, choose_hull_poses, triangulate, view_residuals

MATRIX = np.array([[1000.0, 0.0, 639.5], [0.0, 1000.0, 359.5], [0.0, 0.0, 1.0]])
VIEWS = 24


def _camera_at_zero() -> np.ndarray:
    """A camera 0.33 m from the table's axis, 0.15 m above it, looking at the tuber's middle."""
    return look_at([0.0, -0.30, 0.15], [0.0, 0.0, 0.025])


def _ring(angle_offsets: dict[int, float] | None = None) -> dict[str, np.ndarray]:
    offsets = angle_offsets or {}
    zero = _camera_at_zero()
    return {
        f"v{k:02d}": turntable_cam_from_table(zero, 360.0 * k / VIEWS + offsets.get(k, 0.0))
        for k in range(VIEWS)
    }


def _tuber_points(count: int, rng) -> np.ndarray:
    """Points on an ellipsoid of a tuber's size resting on the table."""
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return directions * [0.045, 0.03, 0.025] + [0.0, 0.0, 0.025]


def _observations(points: np.ndarray, poses: dict, rng, noise_px: float = 0.3):
    """Each point seen by the views whose camera it faces (as a track), with pixel noise."""
    index, names, pixels = [], [], []
    for name, pose in poses.items():
        cam = points @ pose[:3, :3].T + pose[:3, 3]
        centre = -pose[:3, :3].T @ pose[:3, 3]
        facing = (
            np.einsum("ij,ij->i", (points - [0, 0, 0.025]) / np.square([0.045, 0.03, 0.025]), centre - points)
            > 0
        )
        uv = cam[:, :2] / cam[:, 2:3] * MATRIX[[0, 1], [0, 1]] + MATRIX[:2, 2]
        for k in np.flatnonzero(facing):
            index.append(k)
            names.append(name)
            pixels.append(uv[k] + rng.normal(scale=noise_px, size=2))
    return np.array(index), np.array(names), np.array(pixels)


def _ambiguous(poses: dict, rng, turn_deg: float = 0.15) -> dict:
    """Free-mapping-like poses: each camera turned a little about an axis across its view and moved
    so the tuber's middle projects where it did (what the tracks cannot tell apart)."""
    middle = np.array([0.0, 0.0, 0.025])
    out = {}
    for name, pose in poses.items():
        axis = np.append(rng.normal(size=2), 0.0)
        turn = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(turn_deg))[0]
        before = pose[:3, :3] @ middle + pose[:3, 3]
        moved = np.eye(4)
        moved[:3, :3] = turn @ pose[:3, :3]
        moved[:3, 3] = before - moved[:3, :3] @ middle
        out[name] = moved
    return out


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(7)
    points = _tuber_points(600, rng)
    return points, rng


def test_commanded_poses_taken_where_they_explain_the_tracks(scene):
    points, rng = scene
    truth = _ring()
    observations = _observations(points, truth, rng)
    free = _ambiguous(truth, rng)
    free_points = triangulate(*observations, free, MATRIX)
    free_points[np.isnan(free_points)] = 1.0  # a point seen once: SfM keeps none such, marked here
    choice = choose_hull_poses(observations, free, truth, MATRIX, free_points)
    assert choice.source == "commanded", choice.reason
    assert all(np.allclose(choice.poses[n], truth[n]) for n in truth)
    # the points triangulated again on the commanded poses sit on the tuber (noise only)
    seen = np.bincount(observations[0], minlength=len(points)) >= 2
    assert np.median(np.linalg.norm(choice.points[seen] - points[seen], axis=1)) < 1e-4
    assert np.all(choice.points[~seen] == 1.0)
    summary = choice.summary()
    assert summary["free_off_commanded_deg_median"] == pytest.approx(0.15, abs=0.01)
    assert summary["worst_view_bias_px"][0] < summary["worst_view_bias_px"][1]


def test_a_view_that_slipped_keeps_the_free_poses(scene):
    points, rng = scene
    truth = _ring({5: 0.3})  # the table stopped 0.3 deg past its commanded angle in one view
    observations = _observations(points, truth, rng)
    free_points = triangulate(*observations, truth, MATRIX)
    choice = choose_hull_poses(observations, truth, _ring(), MATRIX, free_points)
    assert choice.source == "free"
    assert choice.worst_view == "v05"
    assert "moved otherwise than commanded" in choice.reason
    assert choice.points is free_points
    # the slip hardly shows in the view's rms, its mean residual is what tells
    _, views = view_residuals(*observations, triangulate(*observations, _ring(), MATRIX), _ring(), MATRIX)
    assert views["v05"][1] > TrackMargin().bias_px + TrackMargin().sigmas * views["v05"][2]


def test_too_few_tracks_or_views_without_a_command_keep_the_free_poses(scene):
    points, rng = scene
    truth = _ring()
    few = _observations(points[:20], truth, rng)
    choice = choose_hull_poses(few, truth, truth, MATRIX, points[:20])
    assert (choice.source, choice.reason) == ("free", "too few tracks to compare")
    observations = _observations(points, truth, rng)
    partial = {n: p for n, p in truth.items() if n != "v03"}
    choice = choose_hull_poses(observations, truth, partial, MATRIX, points)
    assert (choice.source, choice.reason) == ("free", "views without a commanded pose")


def test_a_point_seen_once_keeps_its_free_position():
    poses = _ring()
    rng = np.random.default_rng(1)
    points = _tuber_points(80, rng)
    index, names, pixels = _observations(points, poses, rng, noise_px=0.0)
    lonely = index == 0
    first = np.flatnonzero(lonely)[0]
    keep = ~lonely
    keep[first] = True  # point 0 keeps one observation only
    triangulated = triangulate(index[keep], names[keep], pixels[keep], poses, MATRIX)
    assert np.isnan(triangulated[0]).all()
    seen = np.bincount(index[keep], minlength=len(points)) >= 2
    assert seen[1:].sum() > 60
    assert np.allclose(triangulated[seen], points[seen], atol=1e-6)
