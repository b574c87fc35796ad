"""Posed plants' masks judged on their own evidence: growth counted only where it brought the object's
sparse points in (host.masks.grow_to_contain), a textured pot's flecks not left as holes
(host.masks.fill_small_holes), and a smooth pot with no sparse points on its body kept whole by the
column under its lowest points (host.table_pixels)."""

from __future__ import annotations

import numpy as np
import pytest

from agent.drivers.sim.render import rotation_z
from agent.drivers.sim.scene import PinholeCamera, make_scene, varied_camera_for
from host.masks import fill_small_holes, grow_to_contain, points_outside_share

SMALL = PinholeCamera.from_fov(320, 180, 250.0)


def _square_and_points(far: bool):
    mask = np.zeros((120, 120), bool)
    mask[20:100, 20:100] = True
    # the object's points: a ring 5 px outside the tight mask (it is too tight) ...
    ring = [[x, y] for x in range(25, 96, 3) for y in (15, 104)] + [
        [x, y] for y in range(25, 96, 3) for x in (15, 104)
    ]
    inner = [[x, y] for x in range(25, 96, 2) for y in range(25, 96, 2)]
    points = np.array(inner + ring + ([[60, 118]] if far else []), float)  # ... and one stray far below
    return mask, points


def test_growth_that_brings_no_point_in_is_undone_and_not_counted():
    """Seeds 3049 and 3054: one point of 66 (of 105) outside before and after 12 px of growth."""
    mask, _ = _square_and_points(False)
    inner = np.array([[x, y] for x in range(25, 96, 2) for y in range(25, 96, 2)], float)
    stray = np.vstack([inner[:60], [[60, 118]]])  # 1 of 61 outside, 18 px below the mask
    kept, kept_px, before, after = grow_to_contain(mask, stray, np.ones_like(mask))
    assert before > 0.01 and kept_px == 0 and np.array_equal(kept, mask) and before == after


def test_growth_is_counted_up_to_the_last_step_that_brought_points_in():
    for far in (False, True):
        mask, points = _square_and_points(far)
        kept, px, before, after = grow_to_contain(mask, points, np.ones_like(mask))
        assert before > 0.05 and px == 4, (far, px)  # two steps of 2 px bring the ring in, no more
        assert after == pytest.approx(points_outside_share(kept, points))
        assert after <= (1.5 / len(points) if far else 0.0)  # only the stray left outside
        # what was kept is the mask grown by 4 px: the steps towards the stray were undone
        assert kept.sum() < (mask.shape[0] - 2 * 14) ** 2


def test_small_holes_are_flecks_and_large_ones_stay():
    mask = np.zeros((80, 80), bool)
    mask[10:70, 10:70] = True
    mask[20:23, 20:24] = False  # 12 px: a fleck
    mask[40:50, 40:50] = False  # 100 px: background seen between leaves
    filled = fill_small_holes(mask, 24)
    assert filled[20:23, 20:24].all() and not filled[40:50, 40:50].any()
    assert filled.sum() == mask.sum() + 12
    outside = np.zeros_like(mask)  # nothing enclosed, nothing filled
    outside[:, :5] = True
    assert np.array_equal(fill_small_holes(outside, 24), outside)


@pytest.fixture(scope="module")
def smooth_pot_views():
    """Seed 3049's case: a plant whose sparse points stop at 75 mm (leaves, stem, soil and the pot's
    top; its smooth body gave SfM none), 4 views at 320x180 with the pot's pixels."""
    scene = make_scene("potted_plant", seed=45, varied=True)
    pose = varied_camera_for("potted_plant", 45)[1]
    views = []
    for k in range(4):
        turn = np.eye(4)
        turn[:3, :3] = rotation_z(90.0 * k)
        render = scene.render(SMALL, pose, 90.0 * k, outputs=("object_id",), noise_seed=k)
        views.append((pose @ turn, scene.mask(render.object_id, "pot")))
    points = scene.sample_surface("leaf", "stem", "soil", "pot", n=1500, seed=2)
    return views, points[points[:, 2] > 0.075]


def _pot_seen_as_bare(views, points) -> float:
    from host.table_pixels import bare_table_pixels
    from host.turntable_masks import TableTop

    table = TableTop(0.0, 0.15, 1.0)
    bare = pot = 0
    for pose, pot_pixels in views:
        pixels = bare_table_pixels(pot_pixels.shape, pose, SMALL.K, table, points)
        bare, pot = bare + (pixels & pot_pixels).sum(), pot + pot_pixels.sum()
    return bare / pot


def test_a_smooth_pot_without_points_on_its_body_is_not_bare_table(smooth_pot_views, monkeypatch):
    import host.table_pixels as table_pixels

    views, points = smooth_pot_views
    assert _pot_seen_as_bare(views, points) <= 0.01  # the column under the lowest points holds it
    monkeypatch.setattr(table_pixels, "COLUMN_GAP_M", 10.0)  # no column: the slabs' hulls alone
    assert _pot_seen_as_bare(views, points) > 0.2  # the pot's body over the table's image: "bare"


def test_points_down_to_the_table_need_no_column():
    from host.table_pixels import _column_to_table
    from host.turntable_masks import TableTop

    rng = np.random.default_rng(1)
    angle, z = rng.uniform(0, 2 * np.pi, 400), rng.uniform(0.004, 0.1, 400)
    wall = np.column_stack([0.05 * np.cos(angle), 0.05 * np.sin(angle), z])
    table = TableTop(0.0, 0.15, 1.0)
    assert _column_to_table(wall, table) is None
    column = _column_to_table(wall[wall[:, 2] > 0.075], table)
    assert column is not None and column[:, 2].min() == 0.0 and column[:, 2].max() < 0.1


def _plant_masks_with_points_outside(count: int):
    """Four views of a square plant mask holding 130 points, ``count`` of them 20 px outside the mask
    of the first view only (a few stray matches, or a part that view's mask lost)."""
    inner = np.array([[x, y] for x in range(30, 90, 5) for y in range(30, 90, 5)][:130], float)
    names = [f"v{k}" for k in range(4)]
    mask = np.zeros((120, 120), bool)
    mask[25:95, 25:95] = True
    projected = {n: inner.copy() for n in names}
    projected["v0"][:count] = [[110.0, 60.0]] * count
    everywhere = {n: np.ones_like(mask) for n in names}
    nowhere = {n: np.zeros_like(mask) for n in names}
    return {n: mask.copy() for n in names}, projected, everywhere, nowhere


def test_a_plants_few_points_outside_one_view_are_no_missed_part_and_many_are():
    from host.turntable_masks import _grow_and_check

    masks, projected, everywhere, nowhere = _plant_masks_with_points_outside(3)  # 2.3 %: tuning seed 3034
    report = _grow_and_check(masks, projected, everywhere, everywhere, nowhere)
    assert report.outside_share_after > 0.02 and report.problems == [], report.problems
    masks, projected, everywhere, nowhere = _plant_masks_with_points_outside(8)
    report = _grow_and_check(masks, projected, everywhere, everywhere, nowhere)
    assert len(report.problems) == 1 and "(8) fall outside the mask of v0" in report.problems[0]
    assert report.most_grown_px == 0  # 12 px of growth brought none of them in: undone


def _box_points(top: float) -> np.ndarray:
    axis = np.linspace(-0.03, 0.03, 7)
    heights = np.linspace(0.0, top, 30)
    x, y, z = np.meshgrid(axis, axis, heights, indexing="ij")
    return np.column_stack([x.ravel(), y.ravel(), z.ravel()])


def _silhouette(points, pose, matrix, shape=(720, 1280)) -> np.ndarray:
    import cv2

    from host.turntable_masks import project

    uv, _ = project(points, pose, matrix)
    mask = np.zeros(shape, np.uint8)
    cv2.fillConvexPoly(mask, cv2.convexHull(np.round(uv).astype(np.int32)), 1)
    return mask > 0


def _ring_of_views() -> tuple[PinholeCamera, dict]:
    """A light-box camera and its eight views 45 deg apart round the potted plant."""
    camera = PinholeCamera.from_fov(1280, 720, 1000.0)
    pose = varied_camera_for("potted_plant", 45)[1]
    poses = {}
    for k in range(8):
        turn = np.eye(4)
        turn[:3, :3] = rotation_z(45.0 * k)
        poses[f"v{k}"] = pose @ turn
    return camera, poses


def test_masks_reaching_above_the_hulls_top_flag_a_carved_top():
    """Fresh seed 3096: the hull's top 7.6 mm under the plant's (a thin top leaf carved by some
    views), every other check passed."""
    from host.turntable_plant_checks import check_top_in_masks

    camera, poses = _ring_of_views()
    hull = _box_points(0.20)
    quality: list[str] = []
    same = {n: _silhouette(hull, p, camera.K) for n, p in poses.items()}
    good = check_top_in_masks(hull, same, poses, camera.K, quality)
    assert quality == [] and good["max_rise_mm"] < 1.0, good
    taller = {n: _silhouette(_box_points(0.208) if k % 2 else hull, p, camera.K)
              for k, (n, p) in enumerate(poses.items())}  # fmt: skip
    carved = check_top_in_masks(hull, taller, poses, camera.K, quality)
    assert carved["views_over_goal"] == 4 and 6.0 < carved["max_rise_mm"] < 10.0, carved
    assert len(quality) == 1 and "the hull carved the plant's top" in quality[0]


def test_the_top_check_reads_the_masks_against_the_hulls_own_top_not_its_inflated_surface():
    """The plant's hull is meshed a voxel (2 mm) outside itself: against that surface a top 4 mm
    low read 2 mm and passed; the inflation is taken off (and a placed top counts as the top)."""
    from host.turntable_plant_checks import check_top_in_masks

    camera, poses = _ring_of_views()
    hull = _box_points(0.20)
    inflated = hull + [0.0, 0.0, 0.002]
    taller = {n: _silhouette(_box_points(0.204) if k % 2 else hull, p, camera.K)
              for k, (n, p) in enumerate(poses.items())}  # fmt: skip
    quality: list[str] = []
    as_before = check_top_in_masks(inflated, taller, poses, camera.K, quality)
    assert quality == [] and as_before["max_rise_mm"] < 2.5, as_before  # 2 mm hidden
    low = check_top_in_masks(inflated, taller, poses, camera.K, quality, inflation=0.002)
    assert low["views_over_goal"] == 4 and 3.5 < low["max_rise_mm"] < 5.0, low
    assert len(quality) == 1 and "the hull carved the plant's top" in quality[0]
    same = {n: _silhouette(hull, p, camera.K) for n, p in poses.items()}
    quality.clear()
    good = check_top_in_masks(inflated, same, poses, camera.K, quality, inflation=0.002, top=[0.0, 0.0, 0.1])
    assert quality == [] and good["max_rise_mm"] < 1.0, good


@pytest.mark.parametrize(
    ("inflation", "top", "message"),
    [(float("nan"), None, "inflation must be"), (-0.001, None, "inflation must be"),
     ("0.002", None, "inflation must be a number"), (True, None, "inflation must be a number"),
     (0.002, [0.0, np.inf, 0.2], "top must be 3 finite"), (0.002, [0.0, 0.2], "top must be 3 finite")],
)  # fmt: skip
def test_the_top_check_refuses_a_bad_inflation_or_top(inflation, top, message):
    from host.turntable_plant_checks import check_top_in_masks

    with pytest.raises(ValueError, match=message):
        check_top_in_masks(_box_points(0.2), {}, {}, np.eye(3), [], inflation=inflation, top=top)
