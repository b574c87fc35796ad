"""The tuber's top refinement (host.dense.refine_top_by_photoconsistency): its fine grid of heights
sits on the columns' own x/y, and on a textured dome seen from one ring of cameras it brings the
hull's peaked roof down to the dome's top, not short of it at the apex."""

from __future__ import annotations

import math

import numpy as np

from host.dense import HullGrid, _fine_top_grid


def test_the_fine_grid_keeps_every_column_height_on_its_own_x_y():
    spacing = 0.001
    nx, ny = 41, 57
    xs = 0.01 + spacing * np.arange(nx)
    ys = -0.02 + spacing * np.arange(ny)
    x, y = np.meshgrid(xs, ys, indexing="ij")
    top = 0.03 + 0.7 * (x - 0.01) - 0.4 * y  # a plane: linear interpolation is exact on it
    valid = np.ones_like(top, bool)
    grid = HullGrid(np.array([0.01, -0.02, 0.0]), spacing, np.zeros((nx, ny, 2), np.float32))
    shape, step, fine_top, fine_valid, gx, gy = _fine_top_grid(top, valid, grid, 2)
    assert shape == ((nx - 1) * 2 + 1, (ny - 1) * 2 + 1) and step == spacing / 2
    # every fine node's height is the plane's at that node's x/y (cv2.resize put them up to a
    # quarter column off: 0.25 mm x 0.7 on this plane's x slope)
    expected = 0.03 + 0.7 * (gx - 0.01) - 0.4 * gy
    assert np.abs(fine_top - expected).max() < 1e-9
    assert fine_valid.all()


def test_a_fine_node_is_valid_only_where_all_its_columns_are():
    from host.dense import _upsampled

    valid = np.ones((3, 3), bool)
    valid[1, 1] = False
    fine = _upsampled(valid.astype(float), 2) > 1 - 1e-9
    assert fine.shape == (5, 5)
    assert not fine[1:4, 1:4].any()  # every node interpolated from the invalid column
    assert fine[0, 0] and fine[4, 4] and fine[0, 2] and fine[2, 0]
    assert math.isclose(_upsampled(np.array([[0.0, 1.0], [2.0, 3.0]]), 2)[1, 1], 1.5)


WIDTH, HEIGHT, FOCAL = 400, 300, 1125.0
MATRIX = np.array([[FOCAL, 0.0, WIDTH / 2 - 0.5], [0.0, FOCAL, HEIGHT / 2 - 0.5], [0.0, 0.0, 1.0]])
RADIUS = 0.025
CENTRE = np.array([0.003, -0.002, RADIUS])


def _texture(points: np.ndarray) -> np.ndarray:
    """A fixed pattern painted on the surface (a few 3D waves of 1.5-4 mm), so every view sees the same
    skin wherever the sphere's point lands in its image."""
    waves = np.random.default_rng(5).normal(size=(6, 3))
    waves /= np.linalg.norm(waves, axis=1, keepdims=True)
    lengths = np.linspace(0.0015, 0.004, len(waves))
    shade = sum(
        np.sin(2 * math.pi * points @ w / length + k)
        for k, (w, length) in enumerate(zip(waves, lengths, strict=True))
    )
    return np.clip(128 + 20 * shade, 0, 255)


def _dome_views(views: int = 16, elevation_deg: float = 32.0, distance: float = 0.34):
    """(images, masks, poses) of the textured sphere from one ring of cameras above it."""
    from agent.drivers.sim.render import look_at

    u, v = np.meshgrid(np.arange(WIDTH), np.arange(HEIGHT))
    pixels = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1) @ np.linalg.inv(MATRIX).T
    images, masks, poses = {}, {}, {}
    for k in range(views):
        azimuth = 2 * math.pi * k / views
        eye = CENTRE + distance * np.array(
            [math.cos(azimuth), math.sin(azimuth), math.tan(math.radians(elevation_deg))]
        )
        pose = look_at(eye, CENTRE)
        rays = pixels @ pose[:3, :3]
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        offset = eye - CENTRE
        b = rays @ offset
        disc = b * b - (offset @ offset - RADIUS**2)
        hit = disc >= 0
        depth = -b - np.sqrt(np.where(hit, disc, 0.0))
        grey = np.zeros(len(rays))
        grey[hit] = _texture(eye + depth[hit, None] * rays[hit])
        name = f"v{k:02d}"
        images[name] = np.repeat(grey.reshape(HEIGHT, WIDTH, 1), 3, axis=2).astype(np.uint8)
        masks[name] = hit.reshape(HEIGHT, WIDTH)
        poses[name] = pose
    return images, masks, poses


def test_the_refined_top_of_a_textured_dome_reaches_its_apex():
    from host.dense import refine_top_by_photoconsistency, visual_hull

    images, masks, poses = _dome_views()
    floor = (np.array([0.0, 0.0, 1.0]), 0.0)
    hull = visual_hull(masks, poses, MATRIX, (CENTRE - 0.03, CENTRE + 0.03), 0.001, floor_plane=floor)
    apex = CENTRE[2] + RADIUS
    assert hull.vertices[:, 2].max() - apex > 0.003  # the ring's roof: millimetres over the apex
    refined = refine_top_by_photoconsistency(hull, images, poses, MATRIX)
    top = refined.vertices[:, 2].max()
    # the first pass alone, on the roof lowered, stopped 0.81 mm over the apex; with the second 0.02
    assert abs(top - apex) < 0.1e-3, f"refined top {1e3 * (top - apex):+.3f} mm off the apex"


def test_capping_columns_at_their_own_top_leaves_a_sphere_as_it_was():
    """A cap down the column (1 / cos(slope) too steep outside the metric field) pulled the sides in."""
    from host.dense import _cap_columns, _top_surface, field_volume

    spacing, radius = 0.001, 0.025
    axis = np.arange(-0.03, 0.0305, spacing)
    x, y, z = np.meshgrid(axis, axis, axis, indexing="ij")
    field = (radius - np.sqrt(x**2 + y**2 + z**2)).astype(np.float32)  # metric, as hull_field is
    grid = HullGrid(np.array([axis[0]] * 3), spacing, field.copy())
    top = _top_surface(field, grid.origin, spacing)
    ok = np.isfinite(top)
    before = field_volume(grid)
    _cap_columns(grid.field, grid, top, ok, np.zeros_like(top))
    after = field_volume(grid)
    # the vertical cap took 0.34 % of the sphere (its upper sides 0.1-0.3 mm inside)
    assert abs(after / before - 1) < 0.0005, (
        f"capping at the own top changed the volume {after / before - 1:+.4%}"
    )
