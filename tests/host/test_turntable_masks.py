"""Masks learnt from a run's own geometry and colours, the pot found by its shape, and the checks that
flag what they cannot support (host.turntable_masks, host.masks, host.pot)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from agent.drivers.sim.render import rotation_z
from agent.drivers.sim.scene import PinholeCamera, make_scene, varied_camera_for
from agent.errors import ReconstructionError
from host.dense import HullGrid, HullMesh, marching_tetrahedra
from host.masks import grow_to_contain, learn_scene_colours, points_outside_share
from host.pot import find_pot, pot_surface
from host.turntable_masks import learnt_object_masks, silhouette_agreement

SMALL = PinholeCamera.from_fov(320, 180, 250.0)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def _views(scene, pose, n: int = 8):
    """Renders of a turning scene at SMALL size, the poses of the table frame at each angle, truth."""
    images, poses, object_ids = {}, {}, {}
    for k in range(n):
        deg = 360.0 * k / n
        render = scene.render(SMALL, pose, deg, outputs=("color", "object_id"), noise_seed=k)
        table = np.eye(4)
        table[:3, :3] = rotation_z(deg)
        images[f"v{k}"], poses[f"v{k}"], object_ids[f"v{k}"] = render.color, pose @ table, render.object_id
    return images, poses, object_ids


def _small_pose(scene_name: str, seed: int) -> np.ndarray:
    return varied_camera_for(scene_name, seed)[1]


@pytest.fixture(scope="module")
def pinned_purple_tuber():
    """A varied seed whose tuber is off the old palette (b* < 15) and held on a pin above the table."""
    for seed in range(200):
        scene = make_scene("tuber", seed=seed, varied=True)
        skin = scene.primitive("tuber").material.rgb
        if any(p.role == "pin" for p in scene.primitives) and skin[2] > skin[1]:  # bluish: purple/red
            return scene
    pytest.fail("no pinned purple tuber among 200 varied seeds")


def test_a_mask_learnt_from_the_scene_finds_an_off_palette_tuber_and_drops_its_pin(pinned_purple_tuber):
    scene = pinned_purple_tuber
    pose = _small_pose("tuber", scene.seed)
    images, poses, ids = _views(scene, pose)
    # sparse points of the object as SfM would give them: on its textured surface (the plain pin has none)
    sparse = scene.sample_surface("tuber", n=600, seed=1)
    scene_masks = {n: ids[n] >= 0 for n in images}  # the light box removed
    masks, report = learnt_object_masks(
        images, scene_masks, poses, SMALL.K, sparse, posed=True, thin_parts=False
    )
    assert not report.problems
    for name in images:
        truth = scene.mask(ids[name], "tuber")
        assert _iou(masks[name], truth) > 0.93, name
        assert (
            not (masks[name] & scene.mask(ids[name], "pin")).sum() > 0.2 * scene.mask(ids[name], "pin").sum()
        )


def test_masks_that_miss_the_object_are_flagged_not_trusted(pinned_purple_tuber):
    scene = pinned_purple_tuber
    images, poses, ids = _views(scene, _small_pose("tuber", scene.seed), n=4)
    sparse = scene.sample_surface("tuber", n=600, seed=1)
    # a scene mask that cut away the tuber's lower half (a shadow taken for background, say)
    scene_masks = {}
    for name in images:
        truth = scene.mask(ids[name], "tuber")
        rows = np.flatnonzero(truth.any(axis=1))
        cut = ids[name] >= 0
        cut[(rows[0] + rows[-1]) // 2 :] = False
        scene_masks[name] = cut
    _, report = learnt_object_masks(images, scene_masks, poses, SMALL.K, sparse, posed=True, thin_parts=False)
    assert report.problems and "outside the mask" in report.problems[0]


def test_badly_triangulated_points_are_counted_not_grown_for_and_many_are_flagged(pinned_purple_tuber):
    """Points on the empty light box in several views are bad triangulations (weak texture, wrong
    matches): refuted by the images, they are counted, never grown for, and flagged when many."""
    scene = pinned_purple_tuber
    images, poses, ids = _views(scene, _small_pose("tuber", scene.seed), n=4)
    sparse = scene.sample_surface("tuber", n=600, seed=1)
    scene_masks = {n: ids[n] >= 0 for n in images}
    top = sparse[:, 2].max()
    rng = np.random.default_rng(3)

    def with_floating(n: int):  # n points on a thin sheet 2 cm over the tuber: seen against the box
        xy = sparse[rng.choice(len(sparse), n), :2]
        points = np.concatenate([sparse, np.column_stack([xy, np.full(n, top + 0.02)])])
        return learnt_object_masks(images, scene_masks, poses, SMALL.K, points, posed=True, thin_parts=False)

    masks, report = with_floating(20)
    assert not report.problems and report.refuted_points >= 15 and report.most_grown_px == 0
    for name in images:
        assert _iou(masks[name], scene.mask(ids[name], "tuber")) > 0.93, name
    _, report = with_floating(400)  # 40 % of the points
    assert any("onto the empty light box" in problem for problem in report.problems)


def test_colours_are_learnt_from_seeds_not_constants():
    rng = np.random.default_rng(0)
    purple = rng.normal((90, 40, 80), 4, (500, 3)).clip(0, 255).astype(np.uint8)
    blue_box = rng.normal((60, 80, 160), 3, (3000, 3)).clip(0, 255).astype(np.uint8)
    grey_table = rng.normal((70, 70, 70), 3, (3000, 3)).clip(0, 255).astype(np.uint8)
    colours = learn_scene_colours(purple, np.concatenate([blue_box, grey_table]))
    assert (
        colours.object_score(rng.normal((85, 38, 78), 4, (200, 3)).clip(0, 255).astype(np.uint8)).mean()
        > 0.95
    )
    assert colours.object_score(grey_table[:500]).mean() < 0.02
    # a colour no seed covered (the pot's plain side) is still object: the other class cannot explain it
    assert colours.object_score(np.full((10, 3), (240, 240, 40), np.uint8)).all()
    with pytest.raises(ReconstructionError, match="too few"):
        learn_scene_colours(purple[:10], blue_box)


def test_a_tight_mask_is_grown_until_the_points_fit_and_a_wrong_one_is_not():
    mask = np.zeros((100, 100), bool)
    mask[10:90, 10:90] = True
    points = np.array([[x, y] for x in range(8, 93, 2) for y in range(8, 93, 2)], float)
    assert 0.05 < points_outside_share(mask, points) < 0.1
    grown, pixels, before, after = grow_to_contain(mask, points, np.ones_like(mask))
    assert before > 0.05 and after <= 0.01 and 2 <= pixels <= 6 and grown.sum() > mask.sum()
    # half the points outside: not a tight mask but a wrong one (or wrong points): left for the flag
    half = mask.copy()
    half[50:] = False
    same, pixels, before, after = grow_to_contain(half, points, np.ones_like(mask))
    assert pixels == 0 and before == after > 0.3 and np.array_equal(same, half)


def _hull_from_field(inside_fn, spacing=0.002, low=(-0.1, -0.1, -0.004), high=(0.1, 0.1, 0.18)) -> HullMesh:
    axes = [np.arange(lo, hi + spacing, spacing) for lo, hi in zip(low, high, strict=True)]
    x, y, z = np.meshgrid(*axes, indexing="ij")
    field = inside_fn(x, y, z).astype(np.float64)
    vertices, faces = marching_tetrahedra(field, np.array(low), spacing)
    return HullMesh(vertices, faces, None, HullGrid(np.array(low), spacing, field.astype(np.float32)))


def _potted(x, y, z, rim=0.09, r0=0.045, r1=0.06, leaves=True):
    rho = np.hypot(x - 0.01, y + 0.005)  # off centre
    radius = r0 + (r1 - r0) * z / rim
    pot = (z >= 0) & (z <= rim) & (rho <= radius)
    cone = (z > rim) & (rho <= r1 - (z - rim) * 1.5)  # the uncarved cone over the opening
    field = np.where(pot | cone, 0.001, -0.001)
    if leaves:  # two wide, flat leaves well above the rim: wider than the pot
        leaf = (np.abs(z - 0.16) < 0.003) & (np.abs(y) < 0.015) & (np.abs(x) < 0.09)
        field = np.where(leaf, 0.001, field)
    return field


def test_the_pot_is_found_by_its_shape_not_by_the_wider_leaves():
    hull = _hull_from_field(_potted)
    pot = find_pot(hull)
    assert pot.confident, pot.problems
    assert pot.rim_z == pytest.approx(0.09, abs=0.003)
    assert pot.top_diameter == pytest.approx(0.12, abs=0.004)
    assert pot.centre_xy == pytest.approx((0.01, -0.005), abs=0.002)
    assert pot_surface(hull, pot)[:, 2].max() <= pot.rim_z + 1e-9


def test_no_pot_under_the_plant_is_refused_or_flagged():
    with pytest.raises(ReconstructionError, match="pot"):
        # a tuft of leaves standing on the table: no round run at the bottom
        find_pot(_hull_from_field(lambda x, y, z: np.where((np.abs(y) < 0.004) & (z < 0.1) & (z > 0), 1, -1)))
    bulging = _hull_from_field(
        lambda x, y, z: np.where(
            (z >= 0) & (z <= 0.09) & (np.hypot(x, y) <= 0.03 + 0.3 * z * (0.09 - z) / 0.09 * 3), 1, -1
        )
    )
    fit = find_pot(bulging)
    assert not fit.confident


def test_silhouette_agreement_of_a_mesh_with_its_masks():
    hull = _hull_from_field(
        lambda x, y, z: np.where(np.hypot(x, y) ** 2 + (z - 0.05) ** 2 <= 0.03**2, 1, -1),
        spacing=0.0015,
        low=(-0.04, -0.04, 0.01),
        high=(0.04, 0.04, 0.09),
    )
    pose = varied_camera_for("tuber", 0)[1]
    cam = PinholeCamera.from_fov(320, 180, 250.0)
    scene_points = hull.vertices
    uv = scene_points @ pose[:3, :3].T + pose[:3, 3]
    uv = uv[:, :2] / uv[:, 2:] * 250.0 + [cam.cx, cam.cy]
    good = np.zeros((180, 320), np.uint8)
    cv2.fillConvexPoly(good, cv2.convexHull(np.round(uv).astype(np.int32)), 1)
    wrong = np.roll(good, 12, axis=1)
    scores = silhouette_agreement(
        hull.vertices, {"good": good > 0, "wrong": wrong > 0}, {"good": pose, "wrong": pose}, cam.K, 2
    )
    assert scores["good"] > 0.9 and scores["wrong"] < 0.8


def test_a_hull_hanging_below_the_seen_part_of_a_lifted_tuber_is_flagged():
    from host.turntable import TurntableOptions
    from host.turntable_checks import check_underside

    def ellipsoid(lift: float):
        return lambda x, y, z: np.where(
            (x / 0.045) ** 2 + (y / 0.03) ** 2 + ((z - lift - 0.025) / 0.025) ** 2 <= 1, 1, -1
        )

    rng = np.random.default_rng(0)
    for lift, flagged in ((0.0, False), (0.02, True)):
        hull = _hull_from_field(
            ellipsoid(lift), spacing=0.0015, low=(-0.05, -0.04, -0.002), high=(0.05, 0.04, 0.08)
        )
        # sparse points on the lit upper two thirds only (the underside gives no features)
        seen = hull.vertices[hull.vertices[:, 2] > lift + 0.018]
        sparse = seen[rng.choice(len(seen), 400, replace=False)]
        quality: list[str] = []
        figures = check_underside(hull, sparse, {"thickness_m": 0.05}, TurntableOptions(), quality)
        assert figures["gap_m"] > 0.01
        assert bool(quality) is flagged, quality


def test_an_axis_that_the_unseen_underside_may_lengthen_is_flagged():
    # a resting ellipsoid, and the same with the uncarved lip a hull leaves under a belly (here a
    # skirt on the table wider than the equator): only the second depends on the unseen underside
    from host.turntable import TurntableOptions
    from host.turntable_checks import check_underside_support

    def resting(lip: bool):
        def inside(x, y, z):
            body = (x / 0.045) ** 2 + (y / 0.03) ** 2 + ((z - 0.025) / 0.025) ** 2 <= 1
            skirt = (z >= 0) & (z <= 0.004) & ((x / 0.05) ** 2 + (y / 0.034) ** 2 <= 1)
            return np.where(body | (skirt if lip else False), 1, -1)

        return inside

    for lip in (False, True):
        hull = _hull_from_field(
            resting(lip), spacing=0.0015, low=(-0.06, -0.05, -0.0015), high=(0.06, 0.05, 0.06)
        )
        hull.vertices[:, 2] = np.maximum(hull.vertices[:, 2], 0.0)  # the table clips it
        quality: list[str] = []
        figures = check_underside_support(hull, {"lowest_sparse_z_m": 0.012}, TurntableOptions(), quality)
        doubt = max(figures["axis_doubt_m"])
        assert (doubt > 0.004) is lip and bool(quality) is lip, (doubt, quality)


def test_a_mask_that_cut_away_the_lower_outline_is_flagged():
    # a dark disc on a dark table, its lower half shaded towards the table's colour: the mask that
    # follows it leaves no edge outside; one 3 px too tight below (a cut-away underside) does
    from host.turntable_masks import outline_edge_offset

    rng = np.random.default_rng(0)
    v, u = np.mgrid[0:240, 0:320]
    disc = (u - 160) ** 2 + (v - 120) ** 2 <= 60**2
    table = np.array([60, 75, 65], np.float32)
    skin = np.array([150, 110, 70], np.float32)
    shade = np.clip((v - 90) / 90.0, 0, 1)[..., None]  # the lower part darkens towards the table
    image = np.where(disc[..., None], skin * (1 - 0.6 * shade) + table * 0.6 * shade * 0.5, table)
    image = np.clip(image + rng.normal(0, 2.0, image.shape), 0, 255).astype(np.uint8)
    cut = disc & ~(((u - 160) ** 2 + (v - 117) ** 2 > 60**2) & (v > 120))  # 3 px off the lower outline
    scene = np.ones(disc.shape, bool)
    good = outline_edge_offset({"a": image}, {"a": disc}, {"a": scene}, every=1)["a"]
    tight = outline_edge_offset({"a": image}, {"a": cut}, {"a": scene}, every=1)["a"]
    assert good < 0.2 < 0.3 < tight, (good, tight)


def test_the_table_of_a_pose_less_model_is_found_by_its_far_edge():
    # a pose-less model: the cameras at z = 0 on the axis's frame, at an unknown scale (here 0.4);
    # the near edge of the table is out of the frame, the pot's rim is a circle on the axis as well
    from host.masks import object_mask
    from host.turntable import SCENE_MASK
    from host.turntable_masks import far_edge_fit

    scene = make_scene("potted_plant", seed=104, varied=True)
    pose = _small_pose("potted_plant", 104)
    images, poses, _ = _views(scene, pose, n=6)
    height = float((-pose[:3, :3].T @ pose[:3, 3])[2])
    model_units = 0.4
    shifted = {}
    for name, cam_from_table in poses.items():
        moved = cam_from_table @ np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, height], [0, 0, 0, 1.0]])
        moved[:3, 3] *= model_units  # the same rays, the world shrunk about the cameras' height
        shifted[name] = moved
    masks = {name: object_mask(image, SCENE_MASK) for name, image in images.items()}
    table = far_edge_fit(masks, shifted, SMALL.K)
    assert table is not None
    # 320 px wide views: a pixel spans ~2 mm on the far edge (at full size the fit is within ~5 mm)
    assert table.z == pytest.approx(-height * model_units, abs=0.02 * model_units)
    assert table.radius == pytest.approx(0.15 * model_units, abs=0.015 * model_units)
