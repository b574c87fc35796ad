"""Thin leaves in learnt turntable masks: dotted edge-on leaves and 2-3 px leaves end in the mask,
wrong matches on the light box are refuted rather than blamed on the mask, and a mask that really
misses part of the plant is still flagged (host.masks.clean_object_mask, host.turntable_masks)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from agent.drivers.sim.render import rotation_z
from agent.drivers.sim.scene import PinholeCamera, make_scene, varied_camera_for
from host.masks import clean_object_mask, linked_to
from host.turntable_masks import learnt_object_masks, light_box_pixels, refuted_points

SMALL = PinholeCamera.from_fov(320, 180, 250.0)
PLANT_ROLES = ("leaf", "stem", "pot", "soil")


def _body_and_dotted_leaf() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 40x40 body, a dotted diagonal line leaving it (a leaf seen edge-on: one pixel in two) and a
    separate 2 px wide leaf 12 px away from the body."""
    raw = np.zeros((120, 160), bool)
    raw[60:100, 20:60] = True
    dotted = np.zeros_like(raw)
    for k in range(0, 40, 2):
        dotted[58 - k // 2, 61 + k] = True  # the first dot a pixel's gap off the body's corner
    thin = np.zeros_like(raw)
    cv2.line(thin.view(np.uint8), (72, 100), (140, 70), 1, 2)
    return raw | dotted | thin, dotted, thin


def test_a_dotted_edge_on_leaf_chains_to_the_object_and_specks_far_away_do_not():
    raw, dotted, thin = _body_and_dotted_leaf()
    raw[5, 150] = raw[10, 5] = True  # specks far from everything
    plain = clean_object_mask(raw, open_radius=0, fill_holes=False, keep_fraction=0.2)
    assert not (plain & dotted).any()  # each dot (and the thin leaf) far under the kept fraction: dropped
    linked = clean_object_mask(raw, open_radius=0, fill_holes=False, keep_fraction=0.2, link_px=2)
    assert (linked & dotted).sum() >= 0.9 * dotted.sum()
    assert not linked[5, 150] and not linked[10, 5]
    # the 2 px leaf is 12 px from the body: no link reaches it, only the evidence of points on it
    assert not (linked & thin).any()
    seeds = np.zeros_like(raw)
    seeds[84:87, 104:107] = True  # where a sparse point of that leaf projects
    seeded = clean_object_mask(
        raw, open_radius=0, fill_holes=False, keep_fraction=0.2, link_px=2, seeds=seeds
    )
    assert (seeded & thin).sum() == thin.sum()


def test_linked_to_keeps_only_what_reaches_the_core():
    mask = np.zeros((20, 40), bool)
    mask[5:10, 2:6] = mask[7, 9] = mask[7, 30] = True  # core, a fragment 3 px off, one 24 px off
    core = np.zeros_like(mask)
    core[5:10, 2:6] = True
    kept = linked_to(mask, core, 2)
    assert kept[7, 9] and not kept[7, 30] and kept[5:10, 2:6].all()


@pytest.fixture(scope="module")
def plant_views():
    """A varied potted plant turned through 8 views at 320x180 (its leaves 1-4 px wide), the table
    frame's pose at each angle, object ids and sparse points on the plant and its pot."""
    scene = make_scene("potted_plant", seed=41, varied=True)
    pose = varied_camera_for("potted_plant", 41)[1]
    images, poses, ids = {}, {}, {}
    for k in range(8):
        deg = 45.0 * k
        render = scene.render(SMALL, pose, deg, outputs=("color", "object_id"), noise_seed=k)
        table = np.eye(4)
        table[:3, :3] = rotation_z(deg)
        images[f"v{k}"], poses[f"v{k}"], ids[f"v{k}"] = np.array(render.color), pose @ table, render.object_id
    sparse = scene.sample_surface(*PLANT_ROLES, n=800, seed=2)
    return scene, images, poses, ids, sparse


def _thin_leaf_pixels(scene, object_id: np.ndarray) -> np.ndarray:
    """The plant's pixels that are part of a structure at most 3 px wide (leaves seen edge-on, stem)."""
    plant = scene.mask(object_id, "leaf", "stem").astype(np.uint8)
    wide = cv2.dilate(cv2.erode(plant, np.ones((4, 4), np.uint8)), np.ones((4, 4), np.uint8))
    return (plant > 0) & (wide == 0)


def test_thin_leaves_end_in_the_mask_and_wrong_matches_on_the_box_are_refuted(plant_views):
    scene, images, poses, ids, sparse = plant_views
    scene_masks = {n: ids[n] >= 0 for n in images}
    # wrong matches: points floating 3-6 cm beside the plant, seen against the light box
    rng = np.random.default_rng(5)
    top = sparse[:, 2].max()
    floating = np.column_stack(
        [rng.uniform(-0.2, 0.2, 60), rng.uniform(-0.2, 0.2, 60), rng.uniform(top - 0.05, top + 0.05, 60)]
    )
    floating = floating[np.hypot(floating[:, 0], floating[:, 1]) > 0.16]
    points = np.concatenate([sparse, floating])
    masks, report = learnt_object_masks(
        images, scene_masks, poses, SMALL.K, points, posed=True, thin_parts=True
    )
    assert not report.problems, report.problems
    assert report.refuted_points >= 0.8 * len(floating)
    assert report.refuted_points <= len(floating) + 0.02 * len(sparse)  # the plant's own points stand
    thin_total = thin_kept = 0
    for name in images:
        thin = _thin_leaf_pixels(scene, ids[name])
        thin_total += thin.sum()
        thin_kept += (thin & masks[name]).sum()
        truth = scene.mask(ids[name], *PLANT_ROLES)
        assert (masks[name] & truth).sum() >= 0.97 * truth.sum(), name
    assert thin_total > 100 and thin_kept >= 0.95 * thin_total


def test_a_mask_that_misses_a_leaf_is_still_flagged(plant_views):
    """Scene masks that lost the biggest leaf in two views (a shadowed leaf taken for background, say):
    the leaf's points land where no mask may grow, on pixels of the leaf's own colour, not the light
    box's: not refuted, so the masks are flagged, never trusted."""
    scene, images, poses, ids, sparse = plant_views
    leaves = [p for p in scene.primitives if p.role == "leaf"]
    biggest = max(leaves, key=lambda p: p.surface_area())
    scene_masks = {n: ids[n] >= 0 for n in images}
    for name in ("v1", "v5"):
        scene_masks[name] &= ids[name] != biggest.object_id
    _, report = learnt_object_masks(images, scene_masks, poses, SMALL.K, sparse, posed=True, thin_parts=True)
    assert any(problem.startswith("masks:") for problem in report.problems), report.summary()
    assert report.refuted_points <= 0.02 * len(sparse)


def test_the_light_box_is_judged_by_its_colour_too():
    image = np.full((60, 80, 3), 220, np.uint8)
    image[20:40, 30:50] = (120, 60, 40)  # the object
    scene_mask = np.zeros((60, 80), bool)  # a scene mask that lost the object
    box = light_box_pixels(image, scene_mask)
    assert box[0, 0] and not box[30, 40]
    pose = np.eye(4)
    pose[2, 3] = 1.0
    matrix = np.array([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]])
    points = np.array([[0.0, 0.0, 0.0], [-0.35, -0.25, 0.0]])  # on the object, on the box
    assert refuted_points(points, {"a": box, "b": box}, {"a": pose, "b": pose}, matrix).tolist() == [
        False,
        True,
    ]
