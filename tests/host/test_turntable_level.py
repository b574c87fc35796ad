"""The levelling check's table points (host.turntable_level.off_object_points, check_level): the pot's foot lies
inside the object's silhouette in every view and is no table, whatever its height above z = 0."""

from __future__ import annotations

import math
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from agent.errors import ReconstructionError
from host.turntable import TurntableOptions
from host.turntable_level import check_level, level_or_flag, off_object_points
from tests.host.test_turntable_width import ring_poses

WIDTH_PX, HEIGHT_PX, FOCAL_PX = 480, 360, 500.0
CAMERA = np.array([[FOCAL_PX, 0, WIDTH_PX / 2], [0, FOCAL_PX, HEIGHT_PX / 2], [0, 0, 1.0]])
POT_RADIUS, POT_HEIGHT = 0.045, 0.10


def _pot_masks(poses) -> dict[str, np.ndarray]:
    """The pot's silhouette in every view (convex: the hull of its projected rims)."""
    angles = np.linspace(0, 2 * math.pi, 72, endpoint=False)
    ring = np.stack([POT_RADIUS * np.cos(angles), POT_RADIUS * np.sin(angles), np.zeros_like(angles)], axis=1)
    rims = np.vstack([ring, ring + [0, 0, POT_HEIGHT]])
    masks = {}
    for name, pose in poses.items():
        cam = rims @ pose[:3, :3].T + pose[:3, 3]
        uv = (cam[:, :2] / cam[:, 2:3]) * FOCAL_PX + CAMERA[:2, 2]
        mask = np.zeros((HEIGHT_PX, WIDTH_PX), np.uint8)
        cv2.fillConvexPoly(mask, np.round(cv2.convexHull(uv.astype(np.float32))[:, 0]).astype(np.int32), 1)
        masks[name] = mask
    return masks


def _scene_points(
    rng, wall: int, table: int, tilt_deg: float = 0.0, band_tilt_deg: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Sparse points on the pot's lowest centimetre (uniform, or along a band tilted by
    ``band_tilt_deg``: a textured stripe) and on the table around it (tilted by ``tilt_deg`` about x: a
    model off its pose priors)."""
    angle = rng.uniform(0, 2 * math.pi, wall)
    if band_tilt_deg:
        rise = POT_RADIUS * math.tan(math.radians(band_tilt_deg))
        z = 0.005 + rise * np.cos(angle) + rng.normal(0, 2e-4, wall)
    else:
        z = rng.uniform(0, 0.01, wall)
    foot = np.stack([POT_RADIUS * np.cos(angle), POT_RADIUS * np.sin(angle), z], axis=1)
    radius, angle = rng.uniform(0.06, 0.14, table), rng.uniform(0, 2 * math.pi, table)
    top = np.stack([radius * np.cos(angle), radius * np.sin(angle), rng.normal(0, 2e-4, table)], axis=1)
    tilt = math.radians(tilt_deg)
    rotation = np.array(
        [[1, 0, 0], [0, math.cos(tilt), -math.sin(tilt)], [0, math.sin(tilt), math.cos(tilt)]]
    )
    return foot, top @ rotation.T


@pytest.fixture(scope="module")
def rig():
    poses = ring_poses(16, distance=0.5, elevation_deg=30.0, aim_z=0.05)
    return SimpleNamespace(cam_from_world=poses, intrinsics=SimpleNamespace(matrix=CAMERA)), _pot_masks(poses)


def test_the_pots_foot_is_not_taken_for_the_table(rig):
    sfm, masks = rig
    foot, top = _scene_points(np.random.default_rng(1), wall=40, table=60)
    kept = off_object_points(np.vstack([foot, top]), masks, sfm)
    assert len(kept) >= 55  # the table points (a few by the foot hide behind the pot in most views)
    assert np.min(np.hypot(kept[:, 0], kept[:, 1])) > POT_RADIUS + 0.005  # none of the foot's
    quality: list[str] = []
    normal, offset = check_level(kept, TurntableOptions(), quality)
    assert normal[2] == 1.0 and offset == 0.0 and not quality


def test_a_foot_rich_table_poor_model_is_flagged_not_refused(rig):
    # seed 3009's case: 34 of the 36 points near z = 0 on the pot's wall fitted a 5.3 degree table
    sfm, masks = rig
    foot, top = _scene_points(np.random.default_rng(2), wall=40, table=8, band_tilt_deg=5.3)
    points = np.vstack([foot, top])
    with pytest.raises(ReconstructionError, match="levelling"):
        check_level(points, TurntableOptions(), [])  # every point near z = 0: the foot's tilt
    assert len(off_object_points(points, masks, sfm)) <= 8  # the table's own: too few to check it
    quality: list[str] = []
    normal, offset = level_or_flag(points, masks, sfm, TurntableOptions(), quality)
    assert normal[2] == 1.0 and offset == 0.0
    assert len(quality) == 1 and quality[0].startswith("levelling:") and "unconfirmed" in quality[0]


def test_a_tilted_table_is_still_refused_with_its_figures(rig):
    sfm, masks = rig
    foot, top = _scene_points(np.random.default_rng(3), wall=30, table=80, tilt_deg=4.0)
    with pytest.raises(ReconstructionError, match=r"tilted 4\.0 deg .* sparse points off the object on it"):
        check_level(off_object_points(np.vstack([foot, top]), masks, sfm), TurntableOptions(), [])
