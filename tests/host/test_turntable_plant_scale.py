"""Pose-less scale from the pot prior (host.turntable_poseless): the pot found by its wall in the hull of
a model in arbitrary units, clipped at the fitted table; the scale from the rim's diameter, checked
against the rim's height above the table. The masks are the renderer's true ones and the cameras the
true ones scaled into model units, so only the pot-and-scale step is under test."""

from __future__ import annotations

import math
from types import SimpleNamespace
from unittest.mock import patch

import numpy as np
import pytest

from agent.drivers.sim.render import rotation_z
from agent.drivers.sim.scene import PinholeCamera, default_camera_for, make_scene, varied_camera_for
from host.scale import ScalePrior
from host.turntable import TurntableOptions
from host.turntable_masks import TableTop
from host.turntable_poseless import _scale_from_pot_on_table

CAMERA = PinholeCamera.from_fov(480, 270, 375.0)  # 1.6 mm a pixel at the pot
NOMINAL_DISTANCE = 0.5  # host.scale: a pose-less model puts the camera this far from the axis


def _model(scene, world_to_cam: np.ndarray, views: int = 10):
    """(sfm stand-in, object masks, scene masks, table, metres per model unit) of a pose-less model:
    the turntable frame with its origin on the axis at the camera's height, in units that put the
    camera NOMINAL_DISTANCE from the axis, as host.scale's rig gives it."""
    centre = -world_to_cam[:3, :3].T @ world_to_cam[:3, 3]
    metres_per_unit = math.hypot(centre[0], centre[1]) / NOMINAL_DISTANCE
    table_ids = {p.object_id for p in scene.primitives if p.role == "turntable"}
    poses, masks, scene_masks = {}, {}, {}
    for k in range(views):
        angle = 360.0 * k / views
        turn = np.eye(4)
        turn[:3, :3] = rotation_z(angle)
        pose = world_to_cam @ turn  # metres, world origin on the table
        ids = scene.render(CAMERA, world_to_cam, angle, outputs=("object_id",), noise_seed=k).object_id
        model_pose = pose.copy()  # X_model = (X - camera height) / metres_per_unit
        model_pose[:3, 3] = (pose[:3, :3] @ [0.0, 0.0, centre[2]] + pose[:3, 3]) / metres_per_unit
        name = f"v{k}"
        poses[name] = model_pose
        masks[name] = (ids >= 0) & ~np.isin(ids, list(table_ids))
        scene_masks[name] = ids >= 0
    sfm = SimpleNamespace(cam_from_world=poses, intrinsics=SimpleNamespace(matrix=CAMERA.K))
    table = TableTop(-centre[2] / metres_per_unit, 0.15 / metres_per_unit, 1.0 / metres_per_unit)
    return sfm, masks, scene_masks, table, metres_per_unit


@pytest.fixture(scope="module")
def default_plant():
    """The default plant's model; its pot hull is built once for the tests that share it."""
    import host.turntable_poseless as poseless

    scene = make_scene("potted_plant", seed=0)
    built = {}

    def once(sfm, masks, table_z=None):  # the patch lasts the module: only this model is cached
        if masks is not model[1]:
            return build(sfm, masks, table_z)
        if "hull" not in built:
            built["hull"] = build(sfm, masks, table_z)
        return built["hull"]

    build = poseless._pot_hull_unscaled
    model = _model(scene, default_camera_for("potted_plant")[1])
    with patch.object(poseless, "_pot_hull_unscaled", once):
        yield scene, model


def _prior(scene, height_factor: float = 1.0) -> TurntableOptions:
    pot = scene.ground_truth(0.0)["pot"]
    return TurntableOptions(
        scale_prior=ScalePrior(
            pot_diameter_m=pot["top_diameter_m"], pot_height_m=pot["height_m"] * height_factor
        )
    )


def test_pose_less_scale_from_the_pot_in_the_hull_on_the_fitted_table(default_plant):
    scene, (sfm, masks, scene_masks, table, metres_per_unit) = default_plant
    quality: list[str] = []
    estimate, table_z, pot = _scale_from_pot_on_table(sfm, masks, scene_masks, table, _prior(scene), quality)
    assert estimate.scale == pytest.approx(metres_per_unit, rel=0.01)
    assert estimate.spread < 0.02 and not quality, quality
    assert table_z == table.z
    assert pot.rim_z == pytest.approx(0.10, abs=0.002)  # metres above the table
    assert pot.confidence > 0.8


def test_a_prior_that_does_not_fit_the_pot_shows_in_the_spread(default_plant):
    # the pot's height typed 15 % too tall: diameter and height above the table disagree
    scene, (sfm, masks, scene_masks, table, metres_per_unit) = default_plant
    estimate, _, _ = _scale_from_pot_on_table(sfm, masks, scene_masks, table, _prior(scene, 1.15), [])
    assert estimate.spread == pytest.approx(0.15, abs=0.03)
    assert estimate.spread > TurntableOptions().max_scale_disagreement


def test_an_off_centre_pot_under_a_varied_camera_scales_as_well():
    # the rim circle on the static outline assumed the pot on the axis (it fails off centre); the
    # hull does not care where the pot stands. Seed 2013 (a tuning seed of the turntable bench): a red
    # pot 22 mm off the axis
    seed = 2013
    scene = make_scene("potted_plant", seed=seed, varied=True)
    sfm, masks, scene_masks, table, metres_per_unit = _model(
        scene, varied_camera_for("potted_plant", seed)[1]
    )
    assert np.hypot(*scene.ground_truth(0.0)["pot"]["centre_xy_m"]) > 0.02
    estimate, _, pot = _scale_from_pot_on_table(sfm, masks, scene_masks, table, _prior(scene), [])
    assert estimate.scale == pytest.approx(metres_per_unit, rel=0.01)
    assert estimate.spread < 0.02
    assert np.hypot(*pot.centre_xy) > 0.02


def test_a_table_fit_with_the_object_below_it_is_told_apart():
    # a centred pot's rim turns into itself like the table top, and a pose-less table fit can take
    # it: then the pot's own sparse points lie below the "table"
    from host.turntable_poseless import MAX_POINTS_BELOW_TABLE, _share_below

    rig = SimpleNamespace(cam_from_table_at_zero=np.eye(4), distance=0.5)
    rng = np.random.default_rng(3)
    wall = np.column_stack(
        [0.05 * np.cos(a := rng.uniform(0, 6.3, 300)), 0.05 * np.sin(a), rng.uniform(-0.3, -0.2, 300)]
    )
    on_the_rim = SimpleNamespace(rig=rig, z=-0.22, radius=0.05)
    on_the_table = SimpleNamespace(rig=rig, z=-0.3, radius=0.12)
    assert _share_below(wall, on_the_rim, rig) > 0.5 > MAX_POINTS_BELOW_TABLE
    assert _share_below(wall, on_the_table, rig) == 0.0
