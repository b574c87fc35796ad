"""The plant's width with its leaf tips placed by the silhouettes (host.turntable_width), on a
synthetic plant whose masks are drawn from its exact outline: pointed leaves whose sub-pixel tips the
visual hull carves, as on the simulated rig, and masks made to lie in a few views."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from host.dense import visual_hull
from host.turntable_width import WidthOptions, supported_width

WIDTH_PX, HEIGHT_PX, FOCAL_PX = 400, 300, 420.0
CAMERA = np.array([[FOCAL_PX, 0, WIDTH_PX / 2], [0, FOCAL_PX, HEIGHT_PX / 2], [0, 0, 1.0]])
VOXEL = 0.002
VIEWS = 24


def _leaf(azimuth_deg: float, elevation_deg: float, roll_deg: float, half_length: float, half_width: float):
    """A pointed leaf (half-width b (1 - s^2) along its length) from the stem at z = 0.1 m: outline (N, 3)."""
    az, el, roll = (math.radians(a) for a in (azimuth_deg, elevation_deg, roll_deg))
    along = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    side = np.array([-math.sin(az), math.cos(az), 0.0])
    side = side * math.cos(roll) + np.cross(along, side) * math.sin(roll)
    s = np.linspace(-1.0, 1.0, 200)
    half = half_width * (1 - s * s)
    centre = np.array([0.0, 0.0, 0.1]) + along * (half_length + 0.004)
    upper = centre + np.outer(s * half_length, along) + np.outer(half, side)
    lower = centre + np.outer(s[::-1] * half_length, along) - np.outer(half[::-1], side)
    return np.vstack([upper, lower]), centre + along * half_length


# rolled by the camera's elevation: the views that see a leaf's length across see its blade edge-on,
# so its tip is sub-pixel in many of them (the simulated plants' carved tips); a third, inner leaf
LEAVES = [_leaf(20, 10, 25, 0.05, 0.015), _leaf(200, 20, 25, 0.045, 0.014), _leaf(110, 35, -10, 0.03, 0.012)]


def ring_poses(
    views: int = VIEWS, distance: float = 0.45, elevation_deg: float = 25.0, aim_z: float = 0.1
) -> dict[str, np.ndarray]:
    """A camera ``distance`` from the axis, ``elevation_deg`` above the point it aims at on the axis,
    the table turning under it (cam_from_world per view, OpenCV axes)."""
    elevation = math.radians(elevation_deg)
    aim = np.array([0.0, 0.0, aim_z])
    centre = aim + distance * np.array([math.cos(elevation), 0.0, math.sin(elevation)])
    forward = (aim - centre) / distance
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    rotation = np.stack([right, np.cross(forward, right), forward])
    poses = {}
    for step in range(views):
        angle = 2 * math.pi * step / views
        turn = np.array(
            [[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0], [0, 0, 1]]
        )
        pose = np.eye(4)
        pose[:3, :3] = rotation @ turn
        pose[:3, 3] = -rotation @ centre
        poses[f"view{step:02d}"] = pose
    return poses


def _project(points, pose):
    cam = points @ pose[:3, :3].T + pose[:3, 3]
    return (cam[:, :2] / cam[:, 2:3]) * FOCAL_PX + CAMERA[:2, 2]


def _masks(poses, leaves=LEAVES) -> dict[str, np.ndarray]:
    """Pixels whose centre lies inside a leaf's projected outline or the stem (what point-sampled
    silhouettes hold: a tip thinner than a pixel is dotted, then gone)."""
    angles = np.linspace(0, 2 * math.pi, 24, endpoint=False)
    ring = np.stack([0.003 * np.cos(angles), 0.003 * np.sin(angles), np.zeros_like(angles)], axis=1)
    stem = np.vstack([ring + [0, 0, 0.0], ring + [0, 0, 0.12]])
    masks = {}
    for name, pose in poses.items():
        mask = np.zeros((HEIGHT_PX, WIDTH_PX), np.uint8)
        for outline, _ in leaves:
            _fill_centres(mask, _project(outline, pose))
        stem_px = _project(stem, pose).astype(np.float32)
        cv2.fillConvexPoly(mask, np.round(cv2.convexHull(stem_px)[:, 0] * 256).astype(np.int32), 1, shift=8)
        masks[name] = mask
    return masks


def _fill_centres(mask: np.ndarray, polygon: np.ndarray) -> None:
    """Sets the pixels whose centre lies inside ``polygon`` (cv2.fillPoly would also set every pixel
    its outline touches, which keeps a sub-pixel tip a pixel wide)."""
    from matplotlib.path import Path

    low = np.maximum(np.floor(polygon.min(axis=0)).astype(int), 0)
    high = np.minimum(np.ceil(polygon.max(axis=0)).astype(int) + 1, [mask.shape[1], mask.shape[0]])
    ys, xs = np.mgrid[low[1] : high[1], low[0] : high[0]]
    inside = Path(polygon).contains_points(np.column_stack([xs.ravel(), ys.ravel()]))
    mask[ys.ravel()[inside], xs.ravel()[inside]] = 1


def _true_width(leaves=LEAVES) -> float:
    from scipy.spatial.distance import pdist

    return float(pdist(np.vstack([outline[:, :2] for outline, _ in leaves])).max())


@pytest.fixture(scope="module")
def plant():
    poses = ring_poses()
    masks = _masks(poses)
    bounds = (np.array([-0.08, -0.08, 0.0]), np.array([0.08, 0.08, 0.16]))
    hull = visual_hull(masks, poses, CAMERA, bounds, VOXEL, inflate=VOXEL, tolerated_misses=2)
    return poses, masks, hull


def _width(plant, masks=None, **options):
    poses, own_masks, hull = plant
    points = hull.vertices[hull.vertices[:, 2] > 0.104]
    return supported_width(
        points, hull.vertices, hull.faces, VOXEL, masks or own_masks, poses, CAMERA, WidthOptions(**options)
    )


@pytest.fixture(scope="module")
def reference(plant):
    return _width(plant)


def test_carved_tips_are_placed_by_the_silhouettes(reference):
    report = reference
    truth = _true_width()
    # the hull carves the tips the edge-on views miss: the width the hull alone gives is short
    assert report.hull_width_m - truth < -0.003
    assert report.width_m == pytest.approx(truth, abs=0.0015)
    assert not report.problems, report.problems
    ends = report.summary()["support"]["ends"]
    assert all(end["supported"] and end["apex_views"] >= 3 for end in ends)
    assert max(end["extension_mm"] for end in ends) > 1.5


def test_a_blob_in_two_views_moves_no_tip(plant, reference):
    poses, masks, _ = plant
    lied = {name: mask.copy() for name, mask in masks.items()}
    end = reference.ends[0]
    for name in list(poses)[:24:12]:  # two views only, far apart
        u, v = _project((end.moved() + 0.008 * end.direction)[None], poses[name])[0]
        cv2.circle(lied[name], (int(u), int(v)), 3, 1, -1)
        cv2.line(
            lied[name],
            (int(u), int(v)),
            tuple(int(c) for c in _project(end.moved()[None], poses[name])[0]),
            1,
            2,
        )
    report = _width(plant, lied)
    assert report.width_m == pytest.approx(reference.width_m, abs=1e-4)


def test_views_that_disagree_on_a_tip_are_flagged(plant, reference):
    poses, masks, _ = plant
    lied = {name: mask.copy() for name, mask in masks.items()}
    end = reference.ends[0]
    rng = np.random.default_rng(5)
    for name in poses:  # every view's mask reaches beyond the tip, each to a different place
        start = _project(end.moved()[None], poses[name])[0]
        offset = end.moved() + end.direction * rng.uniform(0.004, 0.012) + [0, 0, rng.uniform(-0.01, 0.01)]
        tip = _project(offset[None], poses[name])[0]
        cv2.line(lied[name], tuple(int(c) for c in start), tuple(int(c) for c in tip), 1, 2)
    report = _width(plant, lied)
    assert any(p.startswith("width:") for p in report.problems), report.summary()


def test_an_end_seen_across_by_too_few_views_is_not_trusted(plant):
    # only views that see the end's direction almost square on may measure it: one or two per end
    report = _width(plant, min_scale_share=0.995)
    assert any("measured by" in p and p.startswith("width:") for p in report.problems), report.problems


def test_sparse_points_above_the_hull_are_a_missed_part(plant):
    # seed 3026's case: masks that kept the pot, the hull 138 mm low, the plant's points above it
    from host.turntable_plant_checks import check_sparse_outside_hull

    _, _, hull = plant
    on_leaves = np.vstack([outline[np.r_[40:180:20, 220:360:20]] for outline, _ in LEAVES])  # off the tips
    above = np.array([[0.0, 0.0, 0.15 + 0.01 * k] for k in range(6)])
    quality: list[str] = []
    assert check_sparse_outside_hull(hull, on_leaves, None, quality)["outside"] == 0 and not quality
    summary = check_sparse_outside_hull(hull, np.vstack([on_leaves, above]), None, quality)
    assert summary["outside"] == 6 and quality and quality[0].startswith("hull:")
    refuted = np.r_[np.zeros(len(on_leaves), bool), np.ones(6, bool)]  # on the light box: wrong matches
    assert check_sparse_outside_hull(hull, np.vstack([on_leaves, above]), refuted, [])["outside"] == 0


def _window_view(mask: np.ndarray, triangle=None):
    from host.turntable_width import _View

    corners = np.zeros((0, 3, 2), np.float32) if triangle is None else np.array([triangle], np.float32)
    centres = corners.mean(axis=1) if len(corners) else np.zeros((0, 2), np.float32)
    half = float(np.abs(corners - centres[:, None, :]).max()) if len(corners) else 0.0
    return _View(mask > 0, np.eye(4), corners, np.arange(len(corners)), centres[:, 0], centres[:, 1], half)


def test_a_tip_search_is_clipped_to_the_frame_and_refuses_a_silhouette_at_its_edge():
    from host.turntable_width import _Cut, _reach_px

    up = np.array([0.0, -1.0])
    mask = np.zeros((60, 80), np.uint8)
    mask[9:40, 38:43] = 1  # a leaf ending 9 px under the frame's top edge
    found = _reach_px(_window_view(mask), np.zeros(0, bool), (40.0, 30.0), up, 20.0)  # window crosses it
    assert not isinstance(found, _Cut) and found is not None
    assert found[0] == pytest.approx(21.5)  # rows 30 -> 9, and the pixel's half
    mask[0:9, 38:43] = 1  # the same leaf running out of the frame
    cut = _reach_px(_window_view(mask), np.zeros(0, bool), (40.0, 30.0), up, 40.0)
    assert isinstance(cut, _Cut) and cut.reach_px == pytest.approx(30.5)
    assert isinstance(_reach_px(_window_view(mask), np.zeros(0, bool), (40.0, 1.0), up, 20.0), _Cut)


def test_a_tip_search_that_starts_under_another_part_measures_nothing():
    from host.turntable_width import _reach_px

    mask = np.zeros((60, 80), np.uint8)
    mask[10:50, 20:60] = 1
    # another part's projection over the tip's start: the mask there is that part's, not the tip's
    other = [(25.0, 45.0), (55.0, 45.0), (40.0, 25.0)]
    assert (
        _reach_px(_window_view(mask, other), np.ones(1, bool), (40.0, 35.0), np.array([0.0, -1.0]), 10.0)
        is None
    )
    # no mask at the start at all: the mask stops short of the hull's tip
    found = _reach_px(_window_view(mask * 0), np.zeros(0, bool), (40.0, 35.0), np.array([0.0, -1.0]), 10.0)
    assert found[0] == 0.0
