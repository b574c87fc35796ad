"""Fruit radius from the keyframes' depth rays: a fruit seen from both aisles, the second pass's poses 8 mm
off across the row (the passes' disagreement the odometry leaves), a leaf in front of part of it in some
views. One translation per pass recovers the radius; one sphere through the union of the views does not;
the leaf's pixels are left out by colour; the run's check reads the two sides' radii against each other."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from host.mapping import fruit, fruit_depth
from host.mapping.fruit_radius import combine
from host.mapping.pipeline import _volume_precision

W, H, F = 320, 240, 191.5
K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1.0]])
RED, GREEN = (200, 40, 30), (60, 140, 50)


def _camera(x: float, side: int) -> np.ndarray:
    """Camera -> row frame: at y = -0.6 * side looking across the row (z forward, y down = -z up)."""
    z_axis = np.array([0.0, side, 0.0])
    y_axis = np.array([0.0, 0.0, -1.0])
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([np.cross(y_axis, z_axis), y_axis, z_axis])
    pose[:3, 3] = [x, -0.6 * side, 0.5]
    return pose


def _render(pose: np.ndarray, centre, radius, rng, leaf: bool):
    """Depth (mm) and colour of a red sphere before a green wall, optionally a green leaf before it."""
    w2c = np.linalg.inv(pose)
    c = w2c[:3, :3] @ centre + w2c[:3, 3]
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    d = np.dstack([(u - K[0, 2]) / F, (v - K[1, 2]) / F, np.ones((H, W))]).reshape(-1, 3)
    rays = d / np.linalg.norm(d, axis=1, keepdims=True)
    t, cos_inc = fruit_depth.ray_sphere_range(rays, c, radius)
    hit = cos_inc > 0.05
    z = np.where(hit, t * rays[:, 2], c[2] + 0.4)  # the wall 40 cm behind the fruit
    colour = np.where(hit[:, None], RED, GREEN).astype(float)
    if leaf:  # a blade 6 cm before the fruit over its left third (image columns)
        before = (d[:, 0] * (c[2] - 0.06) < c[0] - 0.4 * radius) & (np.abs(d[:, 1] * c[2] - c[1]) < 0.03)
        z = np.where(before, c[2] - 0.06, z)
        colour[before] = GREEN
    z = z + rng.normal(0, 1.0, z.shape) * 0.0015 * (z / 0.6) ** 2
    colour = np.clip(colour + rng.normal(0, 4, colour.shape), 0, 255).astype(np.uint8)
    return np.round(z * 1000).astype(np.uint16).reshape(H, W), colour.reshape(H, W, 3)


def _keyframes(centre, radius, shift_b, rng):
    kfs = []
    for side, shift in ((1, np.zeros(3)), (-1, shift_b)):
        for x in np.linspace(-0.2, 0.2, 7):
            pose = _camera(float(x), side)
            depth, colour = _render(pose, centre, radius, rng, leaf=len(kfs) % 3 == 0)
            est = pose.copy()
            est[:3, 3] += shift  # the pose the odometry reports for this pass
            kfs.append(SimpleNamespace(pose=est, color=colour, depth_mm=depth))
        if side == 1:  # the end of the row: keyframes that do not see the fruit (5 m away)
            far = _camera(0.0, 1)
            far[:3, 3] = [0.0, -5.0, 0.5]
            kfs += [SimpleNamespace(pose=far, color=None, depth_mm=None)] * 20
    return kfs


def _fruit(centre, radius_guess, rng):
    lab_red = fruit.lab(np.clip(np.array(RED) + rng.normal(0, 6, (200, 3)), 0, 255))
    f = fruit.Fruit(np.asarray(centre, float), radius_guess, 300, 0.0015, 0.6, lab_red.mean(0).tolist())
    f.lab_cov = np.cov(lab_red.T) + np.eye(3)
    return f


def _foliage(rng):
    lab_green = fruit.lab(np.clip(np.array(GREEN) + rng.normal(0, 10, (500, 3)), 0, 255))
    return {"foliage_lab_mean": lab_green.mean(0).tolist(), "foliage_lab_cov": np.cov(lab_green.T).tolist()}


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(3)
    centre, radius = np.array([0.0, 0.0, 0.5]), 0.0262
    kfs = _keyframes(centre, radius, np.array([0.0, 0.008, 0.0]), rng)
    return centre, radius, kfs, _foliage(rng), rng


def test_one_translation_per_pass_recovers_the_radius_the_union_does_not(scene):
    centre, radius, kfs, foliage, rng = scene
    f = _fruit(centre + [0.002, 0.004, -0.002], 0.0245, rng)  # the map's fit: a few mm and 1.7 mm off
    record = fruit_depth.refine_radii([f], kfs, K, np.eye(4), foliage)
    assert record["fruit_refitted"] == 1
    assert f.radius_m == pytest.approx(radius, abs=0.0005)
    assert f.tsdf_radius_m == 0.0245 and f.depth_fit["passes"] == 2 and f.depth_fit["views"] == 14
    assert f.trustworthy, f.reasons
    views = fruit_depth.gather_views([f], kfs, K, np.eye(4), [(np.asarray(f.colour_lab), f.lab_cov)],
                                     (np.asarray(foliage["foliage_lab_mean"]), np.asarray(foliage["foliage_lab_cov"])))[0]  # fmt: skip
    union = fruit_depth.fit_rays(views, f.centre, 0.0245, None, bounds=(0.015, 0.04))
    assert abs(union.radius_m - radius) > 0.002  # the passes' 8 mm became radius


def test_the_leaf_before_the_fruit_is_left_out_by_colour(scene):
    centre, radius, kfs, foliage, rng = scene
    f = _fruit(centre, 0.026, rng)
    model = [(np.asarray(f.colour_lab), f.lab_cov)]
    fol = (np.asarray(foliage["foliage_lab_mean"]), np.asarray(foliage["foliage_lab_cov"]))
    views = fruit_depth.gather_views([f], kfs, K, np.eye(4), model, fol, gate_m=0.1)[0]
    for view in views:  # every kept ray ends on the sphere (of its pass), none on the leaf 6 cm before it
        shift = np.zeros(3) if view.keyframe < 20 else np.array([0.0, 0.008, 0.0])
        c = view.row_to_cam[:3, :3] @ (centre + shift) + view.row_to_cam[:3, 3]
        expected, cos_inc = fruit_depth.ray_sphere_range(view.rays, c, radius)
        assert np.all(cos_inc > 0) and np.percentile(np.abs(view.ranges - expected), 99) < 0.01


def test_a_fruit_no_keyframe_sees_whole_keeps_the_map_radius_and_is_flagged(scene):
    _centre, _radius, kfs, foliage, rng = scene
    f = _fruit([2.0, 0.0, 0.5], 0.026, rng)  # beyond every view's image
    fruit_depth.refine_radii([f], kfs, K, np.eye(4), foliage)
    assert f.radius_m == 0.026 and f.tsdf_radius_m is None and not f.trustworthy
    assert "no keyframe saw it whole" in f.reasons[0]


def test_the_run_check_reads_the_radii_measured_twice():
    """The run check stands on the run's own evidence (host.mapping.fruit_radius): no constant."""
    rng = np.random.default_rng(1)
    fruits = [_fruit([0.0, 0.0, 0.5], 0.026, rng) for _ in range(30)]

    def record(side_sd):
        return combine(fruits, [0.026] * 30, [None] * 30, list(rng.normal(0, side_sd, 30)))

    tight, loose = record(0.0003), record(0.002)
    assert _volume_precision(tight)["passed"] and tight["expected_volume_error_pct"] < 3
    check = _volume_precision(loose)
    assert not check["passed"] and "volume error expected" in check["why"]
    few = _volume_precision(combine(fruits[:2], [0.026, 0.026], [None, None], [0.001, 0.0]))
    assert not few["passed"] and "precision is unknown" in few["why"]
