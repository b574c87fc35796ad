"""Sparse models of views whose camera poses are known (a posed turntable run, or a rig fitted first).

With the poses known there is nothing to map: the verified matches are triangulated with every camera
held at its pose (COLMAP's point triangulator, ``pycolmap.triangulate_points``), which cannot fail to
initialise or drift round a weakly textured ring as free incremental mapping can. What the poses no
longer check is checked here:

- a wrong match cannot pull a held camera, it only leaves a point that fits its rays badly: points
  whose mean reprojection error exceeds ``SfmOptions.known_pose_max_point_error_px`` are dropped
  (most points dropping means the poses are wrong: refused);
- rays that meet at the poses do not prove the intrinsics (views a few degrees apart triangulate
  almost as well with a wrong focal length): the views' own relative rotations (essential matrix of
  every matched pair) must agree with the poses' (``rotation_agreement``); a focal length off by a
  factor k scales them by about k (Middlebury temple: 0.99 right, 0.89 at 0.9x, 0.73 at 0.7x).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import structlog

from agent.errors import ReconstructionError
from host.sfm.model import Intrinsics, SfmOptions

__all__ = ["drop_poorly_fitting_points", "known_pose_model", "prior_model", "rotation_agreement"]

log = structlog.get_logger()

MIN_PAIR_INLIERS = 20  # a pair with fewer verified matches gives no reliable essential matrix
MIN_PAIR_ROTATION_DEG = 3.0  # the ratio of smaller rotations is mostly noise
MIN_CHECKED_PAIRS = 3


def known_pose_model(
    database: Path,
    image_dir: Path,
    work_dir: Path,
    poses: Mapping[str, np.ndarray],
    intrinsics: Intrinsics,
    options: SfmOptions,
) -> pycolmap.Reconstruction:
    """The sparse model of the module doc; raises ``ReconstructionError`` (sfm/mapping, sfm/alignment)
    when the matches contradict the poses or too few points remain."""
    agreement, pairs = rotation_agreement(database, poses, intrinsics)
    model = prior_model(database, image_dir, work_dir, poses)
    triangulated = model.num_points3D()
    error = model.compute_mean_reprojection_error() if triangulated else math.inf
    dropped = drop_poorly_fitting_points(model, options.known_pose_max_point_error_px)
    points = model.num_points3D()
    kept_error = model.compute_mean_reprojection_error() if points else math.inf
    log.info(
        "known-pose triangulation",
        stage="sfm",
        triangulated=triangulated,
        reprojection_px=round(error, 3),
        dropped=dropped,
        points=points,
        kept_reprojection_px=round(kept_error, 3),
        rotation_agreement=None if agreement is None else round(agreement, 4),
        checked_pairs=pairs,
    )
    if agreement is not None and abs(agreement - 1.0) > options.max_rotation_disagreement:
        raise ReconstructionError(
            f"sfm/alignment: the views contradict the known camera poses: their own relative rotations "
            f"are {agreement:.3f}x the poses' (median of {pairs} pairs; want within "
            f"{options.max_rotation_disagreement:.0%}): wrong intrinsics (focal length), camera pose or "
            f"table angles"
        )
    if triangulated and dropped > 0.5 * triangulated:
        raise ReconstructionError(
            f"sfm/mapping: {dropped} of {triangulated} points triangulated with the known camera poses "
            f"reproject more than {options.known_pose_max_point_error_px} px off their features "
            f"({error:.2f} px mean): wrong intrinsics, camera pose or table angles"
        )
    if points < options.min_points:
        raise ReconstructionError(
            f"sfm/mapping: only {points} points triangulated with the known camera poses (too few "
            f"verified matches between neighbouring views)"
        )
    if kept_error > options.max_mean_reprojection_px:
        raise ReconstructionError(
            f"sfm/mapping: the matches do not fit the known camera poses ({kept_error:.2f} px mean "
            f"reprojection error > {options.max_mean_reprojection_px} px): wrong intrinsics, camera "
            f"pose or table angles"
        )
    return model


def rotation_agreement(
    database: Path, poses: Mapping[str, np.ndarray], intrinsics: Intrinsics
) -> tuple[float | None, int]:
    """(median over matched pairs of the rotation angle the pair's own essential matrix gives over
    the angle between its known poses, pairs checked); None when fewer than ``MIN_CHECKED_PAIRS``
    pairs have enough matches and rotation to tell."""
    matrix = intrinsics.matrix
    ratios = []
    with pycolmap.Database.open(database) as db:
        names = {image.image_id: image.name for image in db.read_all_images()}
        # COLMAP keypoints put pixel centres at +0.5, our intrinsics at integers
        keypoints = {i: db.read_keypoints(i)[:, :2].astype(np.float64) - 0.5 for i in names}
        ids = sorted(i for i in names if names[i] in poses)
        for index, first in enumerate(ids):
            for second in ids[index + 1 :]:
                if not db.exists_two_view_geometry(first, second):
                    continue
                inliers = np.asarray(db.read_two_view_geometry(first, second).inlier_matches)
                known = _rotation_deg(
                    np.asarray(poses[names[second]])[:3, :3] @ np.asarray(poses[names[first]])[:3, :3].T
                )
                if len(inliers) < MIN_PAIR_INLIERS or known < MIN_PAIR_ROTATION_DEG:
                    continue
                seen = _pair_rotation_deg(
                    keypoints[first][inliers[:, 0]], keypoints[second][inliers[:, 1]], matrix
                )
                if seen is not None:
                    ratios.append(seen / known)
    if len(ratios) < MIN_CHECKED_PAIRS:
        return None, len(ratios)
    return float(np.median(ratios)), len(ratios)


def _pair_rotation_deg(first: np.ndarray, second: np.ndarray, matrix: np.ndarray) -> float | None:
    """The rotation angle between two views from their matches alone (essential matrix, RANSAC)."""
    essential, inliers = cv2.findEssentialMat(first, second, matrix, cv2.RANSAC, 0.999, 1.0)
    if essential is None or essential.shape != (3, 3):
        return None
    _, rotation, _, _ = cv2.recoverPose(essential, first, second, matrix, mask=inliers)
    return _rotation_deg(rotation)


def _rotation_deg(rotation: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0))))


def drop_poorly_fitting_points(model: pycolmap.Reconstruction, max_error_px: float) -> int:
    """Deletes the points whose mean reprojection error exceeds ``max_error_px``: with the poses held,
    a wrong match (repeated texture along the epipolar line) cannot pull a camera, it only leaves a
    point that fits its rays badly. Returns how many were deleted."""
    bad = [point_id for point_id, point in model.points3D.items() if point.error > max_error_px]
    for point_id in bad:
        model.delete_point3D(point_id)
    return len(bad)


def prior_model(
    database: Path, image_dir: Path, work_dir: Path, prior_poses: Mapping[str, np.ndarray]
) -> pycolmap.Reconstruction:
    """Points triangulated from the verified matches with the cameras held at their prior poses."""
    reconstruction = pycolmap.Reconstruction()
    with pycolmap.Database.open(database) as db:
        for camera in db.read_all_cameras():
            reconstruction.add_camera_with_trivial_rig(camera)
        for image in db.read_all_images():
            if image.name not in prior_poses:
                continue
            keypoints = db.read_keypoints(image.image_id)[:, :2].astype(np.float64)
            posed = pycolmap.Image(
                name=image.name,
                camera_id=image.camera_id,
                image_id=image.image_id,
                points2D=pycolmap.Point2DList([pycolmap.Point2D(p) for p in keypoints]),
            )
            pose = np.asarray(prior_poses[image.name], dtype=np.float64)
            reconstruction.add_image_with_trivial_frame(posed, pycolmap.Rigid3d(pose[:3, :]))
    options = pycolmap.IncrementalPipelineOptions()
    options.triangulation.ignore_two_view_tracks = False
    out_dir = work_dir / "prior_model"
    out_dir.mkdir(exist_ok=True)
    return pycolmap.triangulate_points(reconstruction, database, image_dir, out_dir, options=options)
