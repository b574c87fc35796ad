"""The posed plant's top where the hull carved a leaf that several neighbouring views lost from their
masks (host.turntable_top), and flags kept to the traits they speak for (host.turntable_trait_trust)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from agent.drivers.sim.render import rotation_z
from agent.drivers.sim.scene import PinholeCamera, varied_camera_for
from host.dense import visual_hull
from host.turntable_masks import project
from host.turntable_top import restored_top
from host.turntable_trait_trust import PLANT_SCOPES, plant_scopes, trait_trust

CAMERA = PinholeCamera.from_fov(1280, 720, 1000.0)
VOXEL = 0.002
LEAF_TOP = 0.215  # the post stands 0.20 m, the leaf beside its top reaches 15 mm higher


def _box(low, high) -> np.ndarray:
    corners = np.array(np.meshgrid(*zip(low, high, strict=True), indexing="ij")).reshape(3, -1).T
    return corners.astype(np.float64)


POST = _box((-0.012, -0.012, 0.0), (0.012, 0.012, 0.20))
LEAF = _box((0.004, -0.006, 0.19), (0.034, 0.006, LEAF_TOP))


def _poses(views: int = 16) -> dict[str, np.ndarray]:
    pose = varied_camera_for("potted_plant", 45)[1]
    poses = {}
    for k in range(views):
        turn = np.eye(4)
        turn[:3, :3] = rotation_z(360.0 / views * k)
        poses[f"v{k:02d}"] = pose @ turn
    return poses


def _mask(parts, pose) -> np.ndarray:
    mask = np.zeros((CAMERA.height, CAMERA.width), np.uint8)
    for part in parts:
        uv, _ = project(part, pose, CAMERA.K)
        cv2.fillConvexPoly(mask, cv2.convexHull(np.round(uv).astype(np.int32)), 1)
    return mask > 0


def _carved_plant(missing: int):
    """Masks of the post and its leaf, the leaf lost from ``missing`` neighbouring views, and the
    hull (2 views tolerated, inflated by a voxel, as the plant's)."""
    poses = _poses()
    masks = {
        name: _mask([POST] if k < missing else [POST, LEAF], pose)
        for k, (name, pose) in enumerate(poses.items())
    }
    bounds = (np.array([-0.05, -0.05, 0.0]), np.array([0.05, 0.05, 0.23]))
    hull = visual_hull(masks, poses, CAMERA.K, bounds, VOXEL, inflate=VOXEL, tolerated_misses=2)
    return hull, masks, poses


@pytest.fixture(scope="module")
def carved():
    return _carved_plant(3)


def test_a_leaf_three_views_lost_is_carved_and_its_top_restored_by_the_other_views(carved):
    """Seed 3096: the top leaf dark and edge-on in views 13-15 of 16, the hull 7.6 mm low."""
    hull, masks, poses = carved
    strict = float(hull.vertices[:, 2].max()) - VOXEL
    assert strict < LEAF_TOP - 0.010  # the hull lost the leaf: its top is the post's
    top = restored_top(hull.vertices, masks, poses, CAMERA.K, VOXEL, VOXEL, 2)
    assert top["restored"] and top["problem"] == "" and top["relaxed_misses"] == 4
    assert top["beyond_views"] >= 3 and top["mask_rise_z"] >= top["top_z"] - strict - VOXEL
    assert abs(top["top_z"] - LEAF_TOP) < 0.0015, top["top_z"]
    assert len(top["points"]) and top["points"][:, 2].max() > strict + VOXEL


def test_no_top_is_restored_where_no_mask_reaches_above_the_hull(carved):
    """The relaxed hull alone is no evidence (other parts' cones cross above a plant): with the hull's
    outline 12 mm higher than the post, no mask reaches above it and nothing is restored, though the
    relaxed hull's top (the leaf's) stands 3 mm above that outline's top."""
    hull, masks, poses = carved
    raised = hull.vertices + [0.0, 0.0, 0.012]
    top = restored_top(raised, masks, poses, CAMERA.K, VOXEL, VOXEL, 2)
    assert top["beyond_views"] == 0 and not top["restored"] and top["problem"] == ""
    assert top["top_z"] == pytest.approx(float(raised[:, 2].max()) - VOXEL)


def test_a_top_every_view_agrees_on_stands():
    hull, masks, poses = _carved_plant(1)  # one view lost the leaf: the hull keeps it
    strict = float(hull.vertices[:, 2].max()) - VOXEL
    assert abs(strict - LEAF_TOP) < 0.0015
    top = restored_top(hull.vertices, masks, poses, CAMERA.K, VOXEL, VOXEL, 2)
    assert not top["restored"] and top["top_z"] == strict


def test_a_leaf_lost_by_more_views_than_tolerated_stays_carved_and_the_top_check_flags_it():
    """Five of 16 views without the leaf: more than a quarter, no restoring; the masks of the others
    still reach above the hull's top, so the height is flagged."""
    from host.turntable import TurntableOptions
    from host.turntable_top import plant_top

    hull, masks, poses = _carved_plant(5)
    traits = {"height_above_turntable_m": float(hull.vertices[:, 2].max()) - VOXEL, "width_m": 0.05}
    quality: list[str] = []
    found = plant_top(hull, masks, poses, CAMERA.K, TurntableOptions(), traits, quality)
    assert not found["top"]["restored"] and traits["height_above_turntable_m"] < LEAF_TOP - 0.010
    # the masks above the hull's top (check_top_in_masks), and the placed top's own check: the views
    # whose search starts inside the other parts' projection see nothing of the top and measure nothing
    assert any("the hull carved the plant's top" in line for line in quality), quality
    assert all(line.startswith("height:") for line in quality), quality
    trust = trait_trust(traits, quality, PLANT_SCOPES)
    assert not trust["height_above_turntable_m"]["trustworthy"] and trust["width_m"]["trustworthy"]


def test_plant_top_moves_both_heights_by_the_restored_rise(carved):
    from host.turntable import TurntableOptions
    from host.turntable_top import plant_top

    hull, masks, poses = carved
    strict = float(hull.vertices[:, 2].max()) - VOXEL
    traits = {"height_above_turntable_m": strict, "height_above_rim_m": strict - 0.1, "width_m": 0.05}
    quality: list[str] = []
    found = plant_top(hull, masks, poses, CAMERA.K, TurntableOptions(), traits, quality)
    assert found["top"]["restored"] and quality == [], quality
    assert found["top_in_masks"]["views_over_goal"] == 0
    rise = traits["height_above_turntable_m"] - strict
    assert rise > 0.010 and traits["height_above_rim_m"] == pytest.approx(strict - 0.1 + rise)


TRAITS = {
    "height_above_turntable_m": 0.27,
    "height_above_rim_m": 0.17,
    "pot_rim_z_m": 0.1,
    "pot_top_diameter_m": 0.12,
    "width_m": 0.19,
    "width_x_m": 0.15,
    "width_y_m": 0.19,
    "box_volume_m3": 0.01,
    "convex_hull_volume_m3": 0.004,
    "points": 9000,
}


@pytest.mark.parametrize(
    ("line", "untrusted"),
    [
        ("height: the masks reach more than 3 mm above the hull's top", {"height_above_turntable_m"}),
        ("width: the first end of the width is measured by 1 views", {"width_m"}),
        ("pot: no clear rim (the hull narrows by 0.02)", {"height_above_rim_m", "pot_rim_z_m", "width_m"}),
        ("masks: the hull at the table (4 mm up) spreads over the table", {"height_above_rim_m", "width_m"}),
    ],
)
def test_a_flag_marks_only_the_traits_its_check_speaks_for(line, untrusted):
    trust = trait_trust(TRAITS, [line], PLANT_SCOPES)
    assert "points" not in trust  # a count, not a measured trait
    flagged = {name for name, item in trust.items() if not item["trustworthy"]}
    assert untrusted <= flagged and all(trust[name]["reasons"] == [line] for name in flagged)
    if line.startswith("height:"):
        assert not flagged & {"width_m", "pot_rim_z_m"}
    elif line.startswith(("width:", "pot:", "masks:")):
        assert "height_above_turntable_m" not in flagged


@pytest.mark.parametrize(
    "line",
    [
        "masks: 3.1% of the object's sparse points fall outside the masks of over a quarter of the views",
        "hull: 27 of the plant's 2850 sparse points lie more than 3 mm outside its hull",
        "levelling: the table is tilted 2.4 deg",
        "sfm/reprojection 1.9 px",
        "something new: an unknown check",
    ],
)
def test_a_flag_no_scope_names_marks_every_trait(line):
    trust = trait_trust(TRAITS, [line], PLANT_SCOPES)
    assert all(not item["trustworthy"] and item["reasons"] == [line] for item in trust.values())


def test_tubers_keep_every_flag_run_wide():
    trust = trait_trust({"volume_m3": 1e-4, "axis_lengths_m": [0.1, 0.06, 0.05]}, ["width: x"])
    assert list(trust) == ["volume_m3", "axis_lengths_m"]
    assert not any(item["trustworthy"] for item in trust.values())


def _plant_cloud(leaf_z: float) -> np.ndarray:
    """A pot (radius 60 mm up to 100 mm) and two leaf tips 180 mm apart at ``leaf_z``."""
    angles = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    pot = np.column_stack([0.06 * np.cos(angles), 0.06 * np.sin(angles), np.full(60, 0.05)])
    leaves = np.array([[-0.09, 0.0, leaf_z], [0.09, 0.0, leaf_z], [0.0, 0.02, 0.2]])
    return np.vstack([pot, leaves])


def test_a_pot_flag_leaves_the_width_when_no_rim_could_move_it():
    """Seed 3094: "no clear rim" (rim +2.2 mm) flagged the width too, whose ends stand far above."""
    from host.turntable_trait_trust import width_rim_free

    cloud = _plant_cloud(0.16)
    assert width_rim_free(cloud, cloud[cloud[:, 2] > 0.10])
    # a rim found at 0.17 m (on the leaves) would drop the widest leaves: the width is the rim's
    assert not width_rim_free(cloud, cloud[cloud[:, 2] > 0.17])
    line = ["pot: no clear rim (the hull narrows by 0.00 of its height above it)"]
    free = trait_trust(TRAITS, line, plant_scopes({"width": {"rim_free": True}}))
    assert free["width_m"]["trustworthy"] and not free["height_above_rim_m"]["trustworthy"]
    bound = trait_trust(TRAITS, line, plant_scopes({"width": {"rim_free": False}}))
    assert not bound["width_m"]["trustworthy"]
    assert plant_scopes({}) == PLANT_SCOPES
