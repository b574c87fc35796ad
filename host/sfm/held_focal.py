"""The focal length the views ask for with every camera held at its commanded pose.

A posed run knows its poses (table angles and the camera's calibrated pose) and its intrinsics. Free
mapping keeps the focal length fixed, so it cannot say whether the calibration belongs to the views,
and a copy adjusted with only the camera positions held (rotations free) fixes the focal length
weakly on a small object: right calibrations read 1.18x (varied tuber 3001) and 1.54x (3508, refused).
With the whole poses held, the points triangulated on them and a bundle adjustment that may move
only the points and the focal length, the near and far sides of the object (a tenth of the distance
apart on a tuber) pin it: right calibrations read 0.9949-1.0005x (tubers 3464, 3508, 3460, 3005), and a
calibration 0.7x or 1.3x the true one asks for 0.9927-1.0025x the TRUE one. The poses being wrong shows
too: table angles 3 % off ask for 1.20x, the camera pitched 1 degree for 0.973x (3464). Real views:
the Middlebury temple on its listed poses asks for 0.973x its listed focal length (all 16 views; 8:
0.972x), and its reprojection error drops from 0.246 to 0.195 px with it: its listed poses and focal
length disagree by 2.7 %, which this check flags. What it cannot see: the camera's distance to the
axis off with the focal length right (10 mm closer: 0.992x), which scales the object as the free
model's alignment to the same priors does.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import cv2  # noqa: F401  (must be imported before pycolmap, see host.sfm)
import numpy as np
import pycolmap
import structlog

from host.sfm.known_poses import drop_poorly_fitting_points, prior_model
from host.sfm.model import SfmOptions

__all__ = ["HeldPoseFocal", "held_pose_focal", "held_pose_focal_of_model"]

log = structlog.get_logger()


@dataclass(frozen=True)
class HeldPoseFocal:
    """What the views say of the calibration with the cameras held at the commanded poses."""

    ratio: float  # focal length the views settle on / the given one
    points: int  # points triangulated on the commanded poses
    dropped: int  # of them, fitting their rays worse than known_pose_max_point_error_px
    reprojection_px: float  # mean error of the kept points at the given focal length

    @property
    def dropped_share(self) -> float:
        return self.dropped / self.points if self.points else 1.0

    def summary(self) -> dict:
        return {
            "focal_ratio": round(self.ratio, 5),
            "points": self.points,
            "dropped": self.dropped,
            "reprojection_px": round(self.reprojection_px, 4),
        }


def held_pose_focal(
    database: Path, image_dir: Path, work_dir: Path, poses: Mapping[str, np.ndarray], options: SfmOptions
) -> HeldPoseFocal:
    """The verified matches of ``database`` triangulated with the cameras at ``poses`` (cam_from_world
    4x4), then ``held_pose_focal_of_model``."""
    model = prior_model(database, image_dir, work_dir, poses, options.seed, options.num_threads)
    return held_pose_focal_of_model(model, options)


def held_pose_focal_of_model(model: pycolmap.Reconstruction, options: SfmOptions) -> HeldPoseFocal:
    """On a copy of ``model`` (cameras at their commanded poses): the points that fit their rays badly
    dropped (wrong matches cannot pull a held camera), then a Cauchy-robust bundle adjustment of the
    points and the focal length with every pose held."""
    trial = pycolmap.Reconstruction(model)
    points = trial.num_points3D()
    dropped = drop_poorly_fitting_points(trial, options.known_pose_max_point_error_px)
    if trial.num_points3D() < options.min_points:
        return HeldPoseFocal(math.nan, points, dropped, math.inf)
    reprojection = float(trial.compute_mean_reprojection_error())
    given = {i: float(c.mean_focal_length()) for i, c in trial.cameras.items()}
    adjustment = pycolmap.BundleAdjustmentOptions()
    adjustment.refine_focal_length = True
    adjustment.refine_principal_point = False
    adjustment.refine_extra_params = False
    adjustment.refine_rig_from_world = False  # every camera stays at its commanded pose
    adjustment.print_summary = False
    adjustment.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    adjustment.ceres.loss_function_scale = 1.0
    adjustment.ceres.solver_options.num_threads = options.num_threads
    pycolmap.bundle_adjustment(trial, adjustment)
    ratios = [float(trial.cameras[i].mean_focal_length()) / f for i, f in given.items() if f > 0]
    result = HeldPoseFocal(float(np.median(ratios)) if ratios else math.nan, points, dropped, reprojection)
    log.info("sfm held-pose focal", stage="sfm", **result.summary())
    return result
