"""The pot's rim fitted in the table frame wherever the pot stands (host.pot_rim), on drawn views of
a table and a pot 18 mm off the axis: the static outline's circle is the disc every view covers
(``r - d``, the cause of fresh seeds 3028/3032/3039's +52-58 % scales), the circle fixed in the table
frame is the rim; a prior that disagrees with it is refused, not measured."""

from __future__ import annotations

import math
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from agent.drivers.sim.render import look_at
from agent.errors import ReconstructionError
from host.scale import ScalePrior, TurntableRig
from host.sfm import turntable_cam_from_table
from host.turntable import TurntableOptions
from host.turntable_masks import TableTop
from host.turntable_poseless import _scale_from_rim
from host.turntable_table import fit_rim, static_region

SIZE = (640, 480)
MATRIX = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
TABLE_Z, TABLE_RADIUS = -0.35, 0.11  # the table frame's origin is on the axis at the camera's height
RIM_Z, RIM_RADIUS, FOOT_RADIUS = -0.25, 0.045, 0.035
POT_CENTRE = np.array([0.011, -0.0145])  # 18.2 mm off the axis


def _camera_at_zero() -> np.ndarray:
    return look_at([0.0, -0.5, 0.0], [0.0, 0.0, -0.3])


def _solid(pose, centre_xy, radius_top, radius_bottom, z_top, z_bottom) -> np.ndarray:
    """Convex outline (pixels) of a vertical frustum seen by ``pose``."""
    t = np.linspace(0, 2 * np.pi, 180, endpoint=False)
    rings = [
        np.column_stack([centre_xy[0] + r * np.cos(t), centre_xy[1] + r * np.sin(t), np.full_like(t, z)])
        for r, z in ((radius_top, z_top), (radius_bottom, z_bottom))
    ]
    cam = np.vstack(rings) @ pose[:3, :3].T + pose[:3, 3]
    uv = (cam @ MATRIX.T)[:, :2] / cam[:, 2:3]
    return cv2.convexHull(np.round(uv * 16).astype(np.int32))


def _views(n: int = 24):
    """(poses, scene masks, grey images) of the table and the off-axis pot turning with it."""
    pose0 = _camera_at_zero()
    poses, masks, images = {}, {}, {}
    for k in range(n):
        name = f"v{k:02d}"
        pose = turntable_cam_from_table(pose0, k * 360.0 / n)
        image = np.full((SIZE[1], SIZE[0]), 30, np.uint8)  # the light box
        table = _solid(pose, (0.0, 0.0), TABLE_RADIUS, TABLE_RADIUS, TABLE_Z, TABLE_Z - 0.015)
        pot = _solid(pose, POT_CENTRE, RIM_RADIUS, FOOT_RADIUS, RIM_Z, TABLE_Z)
        cv2.fillConvexPoly(image, table, 110, cv2.LINE_AA, 4)
        cv2.fillConvexPoly(image, pot, 190, cv2.LINE_AA, 4)
        poses[name], masks[name], images[name] = pose, image > 70, image
    return pose0, poses, masks, images


def _fake_sfm(pose0, poses):
    rig = TurntableRig(pose0, pose0[:3, 2].copy(), 0.5, 0.5, 100, 20, "table")
    return SimpleNamespace(cam_from_world=poses, intrinsics=SimpleNamespace(matrix=MATRIX), turntable_rig=rig)


def test_the_static_circle_of_an_off_axis_pot_is_the_disc_every_view_covers():
    pose0, poses, masks, _ = _views()
    rig = _fake_sfm(pose0, poses).turntable_rig
    rim = fit_rim(static_region(masks), rig, MATRIX, TABLE_Z, TABLE_RADIUS)
    offset = float(np.hypot(*POT_CENTRE))
    assert rim is not None
    assert rim.radius == pytest.approx(RIM_RADIUS - offset, rel=0.1)  # 27 mm, not 45 mm


def test_an_off_axis_rim_is_measured_in_the_table_frame():
    pose0, poses, masks, images = _views()
    options = TurntableOptions(
        scale_prior=ScalePrior(pot_diameter_m=2 * RIM_RADIUS, pot_height_m=RIM_Z - TABLE_Z)
    )
    table = TableTop(TABLE_Z, TABLE_RADIUS, 1.0, bounds=True, margin=0.012)
    quality: list[str] = []
    estimate, table_z, pot = _scale_from_rim(_fake_sfm(pose0, poses), masks, table, options, images, quality)
    assert estimate.scale == pytest.approx(1.0, rel=0.015)  # the model is metric here
    assert estimate.spread < options.max_pot_scale_spread
    assert math.dist(pot.centre_xy, POT_CENTRE) < 0.003
    assert pot.top_diameter == pytest.approx(2 * RIM_RADIUS, rel=0.015)
    assert estimate.details["rim_anywhere"]["views_supported"] >= 0.6 and not quality


def test_a_rim_whose_diameter_and_height_disagree_is_refused_with_its_figures():
    pose0, poses, masks, images = _views()
    options = TurntableOptions(scale_prior=ScalePrior(pot_diameter_m=2 * RIM_RADIUS, pot_height_m=0.14))
    table = TableTop(TABLE_Z, TABLE_RADIUS, 1.0, bounds=True, margin=0.012)
    with pytest.raises(ReconstructionError, match=r"scales \d+% apart"):
        _scale_from_rim(_fake_sfm(pose0, poses), masks, table, options, images, [])
