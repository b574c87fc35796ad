"""Closing the underside no camera sees (host.hull_underside) on exact silhouettes of ellipsoids: held
above the table the visual hull's bottom is a cone of tangent planes, too deep by R (1/cos(el) - 1);
the closure takes it back to the true bottom, and leaves alone what the views do see."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from agent.drivers.sim.render import look_at
from host.dense import visual_hull
from host.hull_underside import bottom_surface, close_unseen_underside
from host.traits import tuber_traits

WIDTH, HEIGHT, FOCAL = 640, 480, 900.0
MATRIX = np.array([[FOCAL, 0.0, WIDTH / 2 - 0.5], [0.0, FOCAL, HEIGHT / 2 - 0.5], [0.0, 0.0, 1.0]])


def _ring(elevation_deg: float, target, views: int = 16, distance: float = 0.34) -> dict[str, np.ndarray]:
    poses = {}
    for k in range(views):
        azimuth = 2 * math.pi * k / views
        horizontal = distance * np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
        eye = np.asarray(target) + horizontal + [0.0, 0.0, distance * math.tan(math.radians(elevation_deg))]
        poses[f"v{k:02d}"] = look_at(eye, target)
    return poses


def _ellipsoid_masks(poses, centre, semi_axes, yaw_deg: float) -> dict[str, np.ndarray]:
    """Exact silhouettes: a pixel is inside when its ray meets the ellipsoid."""
    yaw = math.radians(yaw_deg)
    rotation = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    shape = rotation @ np.diag(1.0 / np.asarray(semi_axes) ** 2) @ rotation.T
    u, v = np.meshgrid(np.arange(WIDTH), np.arange(HEIGHT))
    pixels = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1) @ np.linalg.inv(MATRIX).T
    masks = {}
    for name, pose in poses.items():
        rays = pixels @ pose[:3, :3]  # camera to world: R^T d
        origin = -pose[:3, :3].T @ pose[:3, 3] - centre
        a = np.einsum("ij,jk,ik->i", rays, shape, rays)
        b = 2 * rays @ (shape @ origin)
        c = origin @ shape @ origin - 1.0
        masks[name] = (b * b - 4 * a * c >= 0).reshape(HEIGHT, WIDTH)
    return masks


@functools.lru_cache(maxsize=4)  # several tests look at the same hull: built once
def _hull(elevation_deg: float, lift_m: float, semi_axes=(0.045, 0.030, 0.025), yaw_deg: float = 20.0):
    centre = np.array([0.004, -0.003, lift_m + semi_axes[2]])
    poses = _ring(elevation_deg, centre)
    masks = _ellipsoid_masks(poses, centre, semi_axes, yaw_deg)
    bounds = (centre - 0.06, centre + 0.06)
    floor = (np.array([0.0, 0.0, 1.0]), 0.0)
    return visual_hull(masks, poses, MATRIX, bounds, 0.001, floor_plane=floor), poses


@pytest.mark.parametrize("elevation_deg", [25.0, 38.0])
def test_a_held_ellipsoid_gets_its_bottom_back(elevation_deg):
    # no texture here, so no top refinement: the top keeps its own roof; the bottom is what is checked
    lift = 0.025
    hull, poses = _hull(elevation_deg, lift_m=lift)
    cone = lift - hull.vertices[:, 2].min()
    # at most the depth of the tangent plane under the long axis, c (sqrt(1 + (a/c)^2 tan^2) - 1)
    assert 0.003 < cone < 0.025 * (math.hypot(1, 1.8 * math.tan(math.radians(elevation_deg))) - 1)
    closed, report = close_unseen_underside(hull, poses, floor_z=0.0)
    assert report.closed and not report.resting, report.reason
    assert closed.vertices[:, 2].min() == pytest.approx(lift, abs=0.4e-3), cone
    assert report.doubt_m < 0.5e-3  # a true ellipsoid: both fits agree
    assert report.depth_m == pytest.approx(cone, abs=0.6e-3)
    assert report.fit_rms_m < 0.3e-3
    assert 0 < report.volume_removed_m3 < 0.1 * hull.volume
    # the top and the sides are not touched
    assert closed.vertices[:, 2].max() == pytest.approx(hull.vertices[:, 2].max(), abs=1e-6)
    widths = tuber_traits(closed.vertices, closed.faces)["axis_lengths_m"][:2]
    assert np.allclose(widths, tuber_traits(hull.vertices, hull.faces)["axis_lengths_m"][:2], atol=0.3e-3)


def test_a_resting_ellipsoid_is_left_to_the_table():
    hull, poses = _hull(30.0, lift_m=0.0)
    closed, report = close_unseen_underside(hull, poses, floor_z=0.0)
    assert closed is hull and report.resting and not report.closed
    assert "rests on the table" in report.reason
    # without the table's height the same hull is closed, and nothing is added anywhere
    closed, report = close_unseen_underside(hull, poses)
    assert report.closed and closed.volume <= hull.volume
    assert closed.vertices[:, 2].min() == pytest.approx(0.0, abs=0.3e-3)


def test_a_bottom_every_view_sees_is_left_alone():
    # cameras below the equator see the whole underside: nothing is unseen, nothing carved
    hull, poses = _hull(-30.0, lift_m=0.03)
    closed, report = close_unseen_underside(hull, poses)
    assert not report.closed and closed is hull
    assert report.reason


def test_bottom_surface_interpolates_the_zero_crossing():
    field = np.zeros((3, 3, 6), np.float32)
    z = 0.001 * np.arange(6)
    field[:] = (z - 0.0023)[None, None, :]  # inside above 2.3 mm
    field[0, 0] = -1.0  # an empty column
    bottom = bottom_surface(field, np.zeros(3), 0.001)
    assert np.isnan(bottom[0, 0])
    assert bottom[1, 1] == pytest.approx(0.0023, abs=1e-9)


def test_a_closed_bottom_is_flagged_only_when_the_fits_disagree():
    from types import SimpleNamespace

    from host.turntable import TurntableOptions
    from host.turntable_checks import check_underside

    hull, poses = _hull(25.0, lift_m=0.025)
    closed, report = close_unseen_underside(hull, poses, floor_z=0.0)
    on_surface = closed.vertices[closed.vertices[:, 2] > 0.045][::5]  # sparse points: the seen part
    traits = {"thickness_m": 0.05}
    cases = ((0.003, 0.0004, ""), (0.003, 0.004, "depends on the fit"), (0.003, None, "no second fit"),
             (0.017, 0.0004, "deeper than 16.0 mm"))  # fmt: skip
    for depth, doubt, why in cases:
        closed.notes["underside_closure"] = {**report.summary(), "depth_m": depth, "doubt_m": doubt}
        quality: list[str] = []
        check_underside(closed, on_surface, traits, TurntableOptions(), quality)
        assert bool(quality) == bool(why), (depth, doubt, quality)
        assert not quality or why in quality[0]
    # the same hull without a closure: held above the table, its bottom unseen, flagged as such
    quality = []
    check_underside(SimpleNamespace(vertices=hull.vertices, grid=hull.grid, notes={}), on_surface, traits,
                    TurntableOptions(), quality)  # fmt: skip
    assert quality and "held above the table" in quality[0]


def _volume_below(hull, z: float) -> float:
    grid = hull.grid
    heights = grid.origin[2] + grid.spacing * np.arange(grid.field.shape[2])
    return float((grid.field[:, :, heights < z] > 0).sum() * grid.spacing**3)


def test_a_resting_ellipsoids_lip_is_closed_and_it_still_touches_the_table():
    """Resting, the table top clips the cone but leaves a lip round the contact; closed on request,
    the bottom comes back towards the true one and the object keeps standing on the table (the
    untextured top keeps its roof here: the bottom is what is checked)."""
    a, b, c = 0.045, 0.030, 0.025
    hull, poses = _hull(38.0, lift_m=0.0)
    closed, report = close_unseen_underside(hull, poses, floor_z=0.0, close_resting=True)
    assert report.resting and report.closed, report.reason
    assert closed.vertices[:, 2].min() == pytest.approx(0.0, abs=0.3e-3)
    # the grid's nodes lie on whole millimetres: those under 8 mm stand for the slab up to 7.5 mm;
    # the cap of the true ellipsoid below h is pi a b h^2 (3c - h) / (3 c^2)
    height = 0.0075
    cap = math.pi * a * b * height**2 * (3 * c - height) / (3 * c**2)
    lip, left = _volume_below(hull, 0.008) - cap, _volume_below(closed, 0.008) - cap
    assert lip > 0.15 * cap and abs(left) < 0.35 * lip, (cap, lip, left)
    # the sides above the lip are not touched
    widths = tuber_traits(closed.vertices, closed.faces)["axis_lengths_m"][:2]
    assert np.allclose(widths, tuber_traits(hull.vertices, hull.faces)["axis_lengths_m"][:2], atol=0.3e-3)


def test_a_ragged_cone_is_no_seen_skin():
    """Pits in the uncarved cone (its facets cut by the neighbouring views into ridges and slivers, as
    under held seed 3568's 9 mm keel) give mesh normals that point every way, some squarely at a view;
    their columns are unseen, so they stay out of the fit and the bottom closes as on the clean cone
    (taken into the fit, it closed 5.4 mm too deep with a doubt of 0.7 mm, under the flag's 1 mm)."""
    from host.dense import HullGrid, HullMesh
    from host.mesh import marching_cubes

    lift = 0.025
    hull, poses = _hull(38.0, lift_m=lift)  # the held test's hull: built once
    grid = hull.grid
    field = grid.field.copy()
    heights = grid.origin[2] + grid.spacing * np.arange(field.shape[2])
    cone = np.argwhere((field > 0) & (heights[None, None, :] < lift - 0.0015))
    pits = np.random.default_rng(3).choice(len(cone), size=len(cone) // 25, replace=False)
    i, j, k = cone[pits].T
    field[i, j, k] = -np.abs(field[i, j, k]) - 0.5 * grid.spacing
    ragged = HullMesh(
        *marching_cubes(field, grid.origin, grid.spacing), None, HullGrid(grid.origin, grid.spacing, field)
    )
    closed, report = close_unseen_underside(ragged, poses, floor_z=0.0)
    assert report.closed, report.reason
    assert closed.vertices[:, 2].min() == pytest.approx(lift, abs=0.4e-3)
    assert report.fit_rms_m < 0.2e-3
