"""The turntable rig from matches (host.scale.turntable_rig_from_matches) when half the matches are
wrong: the rig that fits the most matches closely, not the one whose Cauchy cost the wrong ones lower."""

from __future__ import annotations

import math

import cv2  # noqa: F401  (before pycolmap, see host.sfm)
import numpy as np

from host.scale import rig_from_params, rig_params, turntable_rig_from_matches
from host.sfm.geometry import turntable_cam_from_table

MATRIX = np.array([[1000.0, 0.0, 640.0], [0.0, 1000.0, 360.0], [0.0, 0.0, 1.0]])


def _rig(elevation_deg: float, sideways_deg: float = 0.0) -> np.ndarray:
    """cam_from_table_at_zero of an upright camera 0.5 from the axis, looking down by ``elevation_deg``
    (turned ``sideways_deg`` about its optical axis)."""
    e, s = math.radians(elevation_deg), math.radians(sideways_deg)
    up = np.array([math.sin(s) * math.cos(e), -math.cos(s) * math.cos(e), -math.sin(e)])
    q = np.array([0.0, 0.0, 1.0]) - up[2] * up
    pose = np.eye(4)
    q /= np.linalg.norm(q)
    pose[:3, :3] = np.column_stack([np.cross(q, up), q, up])
    pose[:3, 3] = 0.5 * q
    return pose


def _pairs(pose0: np.ndarray, count: int, noise_px: float, rng) -> list:
    """(delta, pixels 1, pixels 2) of points on a plant-sized object turned by 15 and 30 deg."""
    pairs = []
    for first in range(0, 360, 30):
        for delta in (15.0, 30.0):
            points = np.column_stack(
                [
                    rng.uniform(-0.06, 0.06, count),
                    rng.uniform(-0.06, 0.06, count),
                    rng.uniform(-0.35, -0.15, count),
                ]
            )
            pixels = []
            for angle in (first, first + delta):
                pose = turntable_cam_from_table(pose0, angle)
                cam = points @ pose[:3, :3].T + pose[:3, 3]
                pixels.append((cam[:, :2] / cam[:, 2:3]) * 1000.0 + [640.0, 360.0])
            pixels[1] = pixels[1] + rng.normal(0.0, noise_px, pixels[1].shape)
            pairs.append((delta, pixels[0], pixels[1]))
    return pairs


def _axis_off_deg(pose: np.ndarray, truth: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip(pose[:3, 2] @ truth[:3, 2], -1.0, 1.0))))


def test_the_rig_most_matches_fit_closely_wins_over_a_loose_fit_of_the_wrong_ones():
    rng = np.random.default_rng(3)
    truth, wrong = _rig(17.0), _rig(6.0, 20.0)
    # a third of the matches fit the true rig closely; the rest fit a rig 23 deg off loosely (1.5 px),
    # which lowers the Cauchy cost of that rig below the true one's (as on fresh seed 3190)
    good, bad = _pairs(truth, 12, 0.1, rng), _pairs(wrong, 24, 1.5, rng)
    pairs = [
        (d, np.vstack([a1, b1]), np.vstack([a2, b2]))
        for (d, a1, a2), (_, b1, b2) in zip(good, bad, strict=True)
    ]
    rig = turntable_rig_from_matches(pairs, MATRIX)
    assert _axis_off_deg(rig.cam_from_table_at_zero, truth) < 1.0
    assert _axis_off_deg(rig_from_params(rig_params(wrong), 0.5), truth) > 15.0
