"""The table's height from its outline: the levelling check's evidence when the table has too few
sparse points of its own.

A plain table top gives few SIFT features: on fresh seed 3032 13 of the 34 sparse points near z = 0
were the table's, the rest the pot's foot, so the plane through them (6.9 deg, 4.2 mm) said nothing
of the table and the run was only "unconfirmed". The table's far edge is in every view, though: the
far half of the circle of the table's top (host.turntable_masks._far_edge_score: on the scene mask's
outline, the light box just beyond) fits at one height only. Scored over heights round z = 0, the
best height (a parabola through the best score and its neighbours) is where the model puts the
table's top: on 3032 and 3024 the score peaks at 0.72 at z = 0 and falls under 0.5 two to four
millimetres off (a table 2 deg tilted spreads its edge over +-5 mm at a 15 cm radius and scores low).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np
import structlog

from agent.errors import ReconstructionError
from host.cloud import fit_plane_ransac

if TYPE_CHECKING:  # the options live with the pipeline that imports this module
    from host.turntable import TurntableOptions

__all__ = ["OutlineLevel", "check_level", "level_or_flag", "off_object_points", "table_height_from_outline"]

log = structlog.get_logger()

HEIGHTS_M = np.arange(-0.02, 0.02 + 1e-9, 0.001)  # searched round z = 0
RADII_M = np.arange(0.05, 0.45, 0.001)
MIN_SCORE = 0.5  # the far edge's share on the outline at the best height (3032, 3024: 0.72)


@dataclass(frozen=True)
class OutlineLevel:
    z_m: float  # the table top's height the outline fits best
    score: float  # the far edge's share on the scene masks' outline there
    radius_m: float

    def confirms(self, max_offset_m: float) -> bool:
        return self.score >= MIN_SCORE and abs(self.z_m) <= max_offset_m

    def summary(self) -> dict:
        return {
            "z_mm": round(self.z_m * 1e3, 2),
            "score": round(self.score, 3),
            "radius_mm": round(self.radius_m * 1e3, 1),
        }


def table_height_from_outline(scene_masks: dict, poses: dict, matrix: np.ndarray) -> OutlineLevel | None:
    """Where (height, radius) the table's far edge runs along the scene masks' outline in six views
    of the ring; None with fewer than two views."""
    from host.turntable_masks import _far_edge_score

    names = [n for n in list(poses)[:: max(1, len(poses) // 6)] if n in scene_masks]
    if len(names) < 2:
        return None
    scores = np.array(
        [[_far_edge_score(scene_masks, poses, matrix, z, RADII_M, n) for n in names] for z in HEIGHTS_M]
    ).mean(axis=1)
    best = scores.max(axis=1)
    k = int(np.argmax(best))
    z = float(HEIGHTS_M[k])
    if 0 < k < len(HEIGHTS_M) - 1:  # the peak between the grid's heights
        left, mid, right = best[k - 1 : k + 2]
        curve = left - 2 * mid + right
        if curve < 0:
            z += float(np.clip(0.5 * (left - right) / curve, -0.5, 0.5)) * float(HEIGHTS_M[1] - HEIGHTS_M[0])
    return OutlineLevel(z, float(best[k]), float(RADII_M[int(np.argmax(scores[k]))]))


# The levelling check of a turntable run (host.turntable): the table plane from its own sparse points,
# else its outline, else the flag
def off_object_points(
    points: np.ndarray, masks: dict, sfm, margin_px: int = 2, misses: int = 2
) -> np.ndarray:
    """The sparse points that are not the object's: outside its masks (grown by ``margin_px``) in more
    than ``misses`` views. A point of the object lies inside its silhouette in every view; the pot's
    foot (its wall's lowest centimetre) does, and would tilt a table plane fitted through it (seeds
    3009, 3017: 34 of 36 points near z = 0 on the wall, the fit 5.3 deg off)."""
    grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin_px + 1, 2 * margin_px + 1))
    outside = np.zeros(len(points), int)
    matrix = sfm.intrinsics.matrix
    for name, mask in masks.items():
        pose = sfm.cam_from_world.get(name)
        if pose is None:
            continue
        cam = points @ pose[:3, :3].T + pose[:3, 3]
        ahead = cam[:, 2] > 1e-6
        uv = np.round(
            (cam[:, :2] / np.where(ahead, cam[:, 2], 1.0)[:, None]) * np.diag(matrix)[:2] + matrix[:2, 2]
        )
        grown = cv2.dilate((np.asarray(mask) > 0).astype(np.uint8), grow)
        height, width = grown.shape
        inside = ahead & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < width) & (uv[:, 1] < height)
        on_object = np.zeros(len(points), bool)
        on_object[inside] = grown[uv[inside, 1].astype(int), uv[inside, 0].astype(int)] > 0
        outside += ~on_object
    return points[outside > misses]


def level_or_flag(points: np.ndarray, masks: dict, sfm, options, quality: list[str], scene_masks=None):
    """The levelling check on the table's own points (``off_object_points``). With too few of them, a posed
    run's table is checked by its outline (host.turntable_level: where the far edge of its top fits
    the scene masks); without that, the plane through every sparse point near z = 0 (the object's
    foot too) is all there is: tilted, it makes the table unconfirmed in ``quality``, not a refusal.
    Fresh seeds 3026 and 3032 were refused by that fit alone (the pot's foot), and their masks were
    wrong (the plant's top left out; the table top taken in): a model nothing else confirms stays
    flagged."""
    table = off_object_points(points, masks, sfm)
    if int(np.sum(np.abs(table[:, 2]) < 0.01)) >= 30:
        return check_level(table, options, quality)
    outline = outline_level(scene_masks, sfm, options)
    if outline is not None:
        return outline
    try:
        return check_level(points, options, quality, what="sparse points near z = 0, the object's foot too,")
    except ReconstructionError as error:
        quality.append(
            f"levelling: too few sparse points off the object near z = 0 to check the table, and "
            f"{str(error).removeprefix('turntable/levelling: ')}: the table is unconfirmed"
        )
        return (np.array([0.0, 0.0, 1.0]), 0.0)


def outline_level(scene_masks, sfm, options):
    """The floor (z = 0) when the table's outline confirms it (host.turntable_level), else None."""
    if scene_masks is None:
        return None
    level = table_height_from_outline(scene_masks, sfm.cam_from_world, sfm.intrinsics.matrix)
    if level is None:
        return None
    log.info("table plane from its outline", **level.summary())
    return (np.array([0.0, 0.0, 1.0]), 0.0) if level.confirms(options.max_level_offset_m) else None


def check_level(
    points: np.ndarray,
    options: TurntableOptions,
    quality: list[str],
    what: str = "sparse points off the object",
) -> tuple[np.ndarray, float]:
    """The turntable plane from sparse points off the object (``off_object_points``) near z = 0; returns the
    floor plane used (z = 0, the frame the pose priors define) after checking that the fitted plane
    agrees with it."""
    floor = (np.array([0.0, 0.0, 1.0]), 0.0)
    low = points[np.abs(points[:, 2]) < 0.01]
    if len(low) < 30:  # a plain turntable gives few features: nothing to check against, not a fault
        log.info("table plane not checked", sparse_points_near_table=len(low))
        return floor
    normal, offset, inliers = fit_plane_ransac(low, threshold=0.001, iterations=300, seed=0)
    if normal[2] < 0:
        normal, offset = -normal, -offset
    tilt = math.degrees(math.acos(min(1.0, abs(float(normal[2])))))
    height = -offset / normal[2]
    log.info("table plane", tilt_deg=round(tilt, 3), z_mm=round(height * 1e3, 3), inliers=int(inliers.sum()))
    if tilt > options.max_level_tilt_deg or abs(height) > options.max_level_offset_m:
        raise ReconstructionError(
            f"turntable/levelling: the table plane fitted to the model is tilted {tilt:.1f} deg and at "
            f"z = {height * 1e3:.1f} mm ({int(inliers.sum())} of {len(low)} {what} on it), but the pose "
            f"priors put it at z = 0 (wrong camera pose or angles?)"
        )
    return floor
