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
    # how much worse the given focal length fits than the settled one, in units of the residuals'
    # own variance: the cost's curvature along the focal length, so |ratio - 1| / sqrt(significance)
    # is how precisely the views fix the ratio
    significance: float = math.inf

    @property
    def precision(self) -> float:
        """The ratio's standard error as the cost's curvature gives it (0 when it did not move)."""
        deviation = abs(self.ratio - 1.0)
        if deviation == 0.0:
            return 0.0
        return deviation / math.sqrt(self.significance) if self.significance > 0 else math.inf

    @property
    def least_error(self) -> float:
        """How far off the calibration is at the least, as the views say it (|ratio - 1| less two
        standard errors; 0 when that is all the views can tell)."""
        if not math.isfinite(self.ratio):
            return math.nan
        return max(abs(self.ratio - 1.0) - 2.0 * self.precision, 0.0)

    @property
    def dropped_share(self) -> float:
        return self.dropped / self.points if self.points else 1.0

    def summary(self) -> dict:
        return {
            "focal_ratio": round(self.ratio, 5),
            "points": self.points,
            "dropped": self.dropped,
            "reprojection_px": round(self.reprojection_px, 4),
            "significance": round(self.significance, 2) if math.isfinite(self.significance) else None,
            "precision": round(self.precision, 5) if math.isfinite(self.precision) else None,
            "least_error": round(self.least_error, 5) if math.isfinite(self.least_error) else None,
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
    at_given = pycolmap.Reconstruction(trial)
    pycolmap.bundle_adjustment(at_given, _held_adjustment(options, refine_focal=False))
    pycolmap.bundle_adjustment(trial, _held_adjustment(options, refine_focal=True))
    for adjusted in (at_given, trial):
        adjusted.update_point_3d_errors()  # each point's error as adjusted, not as triangulated
    ratios = [float(trial.cameras[i].mean_focal_length()) / f for i, f in given.items() if f > 0]
    result = HeldPoseFocal(
        float(np.median(ratios)) if ratios else math.nan,
        points,
        dropped,
        reprojection,
        _significance(at_given, trial),
    )
    log.info("sfm held-pose focal", stage="sfm", **result.summary())
    return result


def _held_adjustment(options: SfmOptions, refine_focal: bool) -> pycolmap.BundleAdjustmentOptions:
    """Points (and the focal length if ``refine_focal``) adjusted, every camera held at its pose."""
    adjustment = pycolmap.BundleAdjustmentOptions()
    adjustment.refine_focal_length = refine_focal
    adjustment.refine_principal_point = False
    adjustment.refine_extra_params = False
    adjustment.refine_rig_from_world = False  # every camera stays at its commanded pose
    adjustment.print_summary = False
    adjustment.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    adjustment.ceres.loss_function_scale = 1.0
    adjustment.ceres.solver_options.num_threads = options.num_threads
    return adjustment


def _significance(at_given: pycolmap.Reconstruction, settled: pycolmap.Reconstruction) -> float:
    """(cost at the given focal length - cost at the settled one) / the residuals' variance, each
    cost the sum of squared reprojection errors (a point's mean error squared times its track's
    length). Fresh posed tuber run 5 at 16 views and 0.4x: 199 points on tracks of 2-4 views read
    0.674x the calibrated focal length at 0.246 px against 0.248 px at the given one: significance
    22.5, so the ratio is known to +-6.9 % only, and the ratio alone had refused the run."""

    def cost(model: pycolmap.Reconstruction) -> tuple[float, int]:
        errors = [(p.error, len(p.track.elements)) for p in model.points3D.values()]
        return sum(e * e * n for e, n in errors), sum(n for _, n in errors)

    given_cost, observations = cost(at_given)
    settled_cost, _ = cost(settled)
    residual_dof = 2 * observations - 3 * settled.num_points3D() - 1
    if residual_dof <= 0 or settled_cost <= 0.0:
        return math.inf if given_cost > settled_cost else 0.0
    return max(given_cost - settled_cost, 0.0) / (settled_cost / residual_dof)
