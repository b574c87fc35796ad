"""Masks that hold the table: the bare table taken out by geometry when the pot has the table's colour
(host.table_pixels), the hull's footprint check that sees a table held in the masks, and a rim found
below the pot's top (host.turntable_plant_checks)."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from agent.drivers.sim.render import rotation_z
from agent.drivers.sim.scene import PinholeCamera, make_scene, varied_camera_for
from host.dense import HullGrid
from host.pot import PotFit
from host.turntable_masks import learnt_object_masks
from host.turntable_plant_checks import check_table_in_hull, check_wall_above_rim

SMALL = PinholeCamera.from_fov(320, 180, 250.0)
PLANT_ROLES = ("leaf", "stem", "pot", "soil")
SPACING = 0.002
TABLE_RADIUS = 0.15


def _grid(inside) -> SimpleNamespace:
    """A hull (its field only) on a 2 mm grid over the table, ``inside(x, y, z)`` -> bool."""
    axis = np.arange(-0.17, 0.17 + 1e-9, SPACING)
    heights = np.arange(-0.004, 0.16 + 1e-9, SPACING)
    x, y, z = np.meshgrid(axis, axis, heights, indexing="ij")
    field = np.where(inside(x, y, z) & (z > 0), SPACING, -SPACING).astype(np.float32)
    return SimpleNamespace(grid=HullGrid(np.array([axis[0], axis[0], heights[0]]), SPACING, field))


def _pot(x, y, z, rim=0.10, foot_r=0.045, top_r=0.06, centre=(0.02, 0.0)):
    """A frustum pot (widening upward) with a stem and a flat leaf over it."""
    r = np.hypot(x - centre[0], y - centre[1])
    wall = (z <= rim) & (r <= foot_r + (top_r - foot_r) * z / rim)
    stem = (r <= 0.004) & (z <= 0.15)
    leaf = (np.abs(z - 0.13) <= 0.002) & (np.abs(y) <= 0.02) & (np.abs(x) <= 0.08)
    return wall | stem | leaf


def _table_cone(x, y, z, elevation_deg=40.0):
    """What masks holding the table top carve: the table's disc, narrowing upward as the views'
    silhouettes of a flat disc seen from ``elevation_deg`` allow."""
    return np.hypot(x, y) <= TABLE_RADIUS - z / np.tan(np.radians(elevation_deg))


def test_a_pot_on_the_table_passes_and_a_hull_holding_the_table_is_flagged():
    quality: list[str] = []
    good = check_table_in_hull(_grid(_pot), TABLE_RADIUS, quality)
    assert not quality and not good["table_in_masks"]
    assert good["top_share"] < 0.15 and good["edge_share"] == 0.0 and good["spread"] < 1.0
    held = check_table_in_hull(
        _grid(lambda x, y, z: _pot(x, y, z) | _table_cone(x, y, z)), TABLE_RADIUS, quality
    )
    assert held["table_in_masks"] and held["top_share"] > 0.8 and held["edge_share"] > 0.5
    assert len(quality) == 1 and "the masks hold the table top" in quality[0]


def test_without_the_tables_radius_the_spread_still_sees_the_table():
    quality: list[str] = []
    held = check_table_in_hull(_grid(lambda x, y, z: _pot(x, y, z) | _table_cone(x, y, z)), None, quality)
    assert held["spread"] > 1.3 and held["table_in_masks"] and "times its section" in quality[0]
    assert "or lost what stands on it" in quality[0]
    assert "top_share" not in held


def test_a_rim_found_below_the_pots_top_is_flagged_and_the_true_rim_is_not():
    hull = _grid(_pot)
    true = PotFit(rim_z=0.10, foot_z=0.002, top_diameter=0.12, centre_xy=(0.02, 0.0), roundness=1.0,
                  line_rms_rel=0.0, slices=50, problems=(), confidence=1.0, rim_narrowing=0.5)  # fmt: skip
    assert check_wall_above_rim(hull, true) == []
    low = replace(true, rim_z=0.044, top_diameter=2 * (0.045 + 0.015 * 0.44))
    problems = check_wall_above_rim(hull, low)
    assert len(problems) == 1 and "goes on above the rim found at 44 mm" in problems[0]


@pytest.fixture(scope="module")
def grey_pot_on_grey_table():
    """Seed 3032's look: a varied potted plant whose pot has the table's own colour, 8 views at
    320x180, the table frame's pose at each angle, object ids and sparse points on plant and pot."""
    scene = make_scene("potted_plant", seed=43, varied=True)
    table = next(p for p in scene.primitives if p.role == "turntable")
    for part in scene.primitives:
        if part.role == "pot":
            part.material = replace(part.material, rgb=table.material.rgb)
    pose = varied_camera_for("potted_plant", 43)[1]
    images, poses, ids = {}, {}, {}
    for k in range(8):
        turn = np.eye(4)
        turn[:3, :3] = rotation_z(45.0 * k)
        render = scene.render(SMALL, pose, 45.0 * k, outputs=("color", "object_id"), noise_seed=k)
        images[f"v{k}"], poses[f"v{k}"], ids[f"v{k}"] = np.array(render.color), pose @ turn, render.object_id
    return scene, images, poses, ids, scene.sample_surface(*PLANT_ROLES, n=800, seed=2)


def _held_shares(scene, images, masks, ids) -> tuple[float, float]:
    """(share of the table's pixels in the masks, share of the pot's pixels in them) over all views."""
    table_px = held = pot_px = kept = 0
    for name in images:
        table, pot = scene.mask(ids[name], "turntable"), scene.mask(ids[name], "pot")
        table_px, held = table_px + table.sum(), held + (masks[name] & table).sum()
        pot_px, kept = pot_px + pot.sum(), kept + (masks[name] & pot).sum()
    return held / table_px, kept / pot_px


def test_the_bare_table_leaves_the_masks_of_a_pot_of_the_tables_colour(grey_pot_on_grey_table, monkeypatch):
    import host.turntable_masks as turntable_masks

    scene, images, poses, ids, sparse = grey_pot_on_grey_table
    scene_masks = {n: ids[n] >= 0 for n in images}
    masks, report = learnt_object_masks(
        images, scene_masks, poses, SMALL.K, sparse, posed=True, thin_parts=True
    )
    assert report.bare_table_dropped_px > 0
    held, kept = _held_shares(scene, images, masks, ids)
    # at 320x180 the 2 mm margin round the object's points is 2 px (7 mm): the table beside the pot's
    # foot stays (on the full-size seed 3032 the hull's foot came out 4 mm wide of the pot's)
    assert held <= 0.08 and kept >= 0.97, (held, kept)
    monkeypatch.setattr(turntable_masks, "_bare_table", lambda *args: None)  # colours alone: the table in
    masks, _ = learnt_object_masks(images, scene_masks, poses, SMALL.K, sparse, posed=True, thin_parts=True)
    assert _held_shares(scene, images, masks, ids)[0] > 0.5


def test_the_tables_outline_confirms_its_height_and_refuses_a_model_6mm_off():
    """Full-size views (the bench's and the rig's: a pixel is ~1 mm at the table's edge; at 640x360
    the far edge's pixel rounding alone puts the table 2.5-3.6 mm low)."""
    from host.turntable_level import table_height_from_outline

    camera = PinholeCamera.from_fov(1280, 720, 1000.0)
    scene = make_scene("potted_plant", seed=44, varied=True)
    pose = varied_camera_for("potted_plant", 44)[1]
    scene_masks, poses = {}, {}
    for k in range(6):
        turn = np.eye(4)
        turn[:3, :3] = rotation_z(60.0 * k)
        render = scene.render(camera, pose, 60.0 * k, outputs=("object_id",), noise_seed=k)
        scene_masks[f"v{k}"], poses[f"v{k}"] = render.object_id >= 0, pose @ turn
    level = table_height_from_outline(scene_masks, poses, camera.K)
    assert abs(level.z_m) <= 0.0015 and level.confirms(0.003), level.summary()
    lowered = np.eye(4)
    lowered[2, 3] = -0.006  # the model's frame 6 mm below the true one: the table at z = +6 mm in it
    off = table_height_from_outline(scene_masks, {n: p @ lowered for n, p in poses.items()}, camera.K)
    assert abs(off.z_m - level.z_m - 0.006) <= 0.001 and not off.confirms(0.003), off.summary()


def test_a_plants_few_high_points_bound_its_masks_and_a_stray_one_does_not():
    """Seed 3026: the pot holds 98 % of the sparse points, the dark upper plant the highest 2 %."""
    from host.plant_points import plant_points
    from host.turntable_masks import TableTop, object_points

    rng = np.random.default_rng(3)
    angle, z = rng.uniform(0, 2 * np.pi, 2400), rng.uniform(0.005, 0.1, 2400)
    pot = np.column_stack([0.05 * np.cos(angle), 0.05 * np.sin(angle), z])
    stem = np.column_stack([rng.normal(0, 0.002, 45), rng.normal(0, 0.002, 45), np.linspace(0.15, 0.27, 45)])
    stray = np.array([[0.12, -0.1, 0.2]])
    points = np.vstack([pot, stem, stray])
    table = TableTop(0.0, 0.15, 1.0)
    assert object_points(points, table)[:, 2].max() < 0.15  # the rank trim takes the whole upper plant
    kept = plant_points(points, table)
    assert kept[:, 2].max() > 0.26 and not np.any(np.all(np.isclose(kept, stray[0]), axis=1))
    assert len(kept) >= 0.95 * (len(pot) + len(stem))


def test_a_rim_found_under_a_bitten_wall_is_flagged_by_the_walls_area():
    """Seed 3055: a mask lost part of the wall in a view, its sections stopped being round, and the
    rim came out at 26 mm of 100."""

    def bitten(x, y, z):
        r, angle = np.hypot(x - 0.02, y), np.arctan2(y, x - 0.02)
        bites = (z > 0.03) & (z < 0.07) & (r > 0.03) & (np.cos(5 * angle) > 0.6)  # five notches
        return _pot(x, y, z) & ~bites

    hull = _grid(bitten)
    low = PotFit(rim_z=0.026, foot_z=0.002, top_diameter=2 * (0.045 + 0.015 * 0.26), centre_xy=(0.02, 0.0),
                 roundness=1.0, line_rms_rel=0.0, slices=12, problems=(), confidence=1.0, rim_narrowing=0.5)  # fmt: skip
    problems = check_wall_above_rim(hull, low)
    assert len(problems) == 1 and "26 mm" in problems[0] and "of the rim circle's area" in problems[0], (
        problems
    )
