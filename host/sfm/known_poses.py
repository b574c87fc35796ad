"""Sparse models of views whose camera poses are known (a posed turntable run, or a rig fitted first).

With the poses known there is nothing to map: the verified matches are triangulated with every camera
held at its pose (COLMAP's point triangulator, ``pycolmap.triangulate_points``), which cannot fail to
initialise or drift round a weakly textured ring as free incremental mapping can. What the poses no
longer check is checked here:

- a wrong match cannot pull a held camera, it only leaves a point that fits its rays badly: points
  whose mean reprojection error exceeds ``SfmOptions.known_pose_max_point_error_px`` are dropped
  (most points dropping means the poses are wrong: refused);
- the verified matches of every pair against the epipolar lines the known poses draw
  (``epipolar_agreement``, logged): no refusal on it, since it does not separate wrong poses from
  right ones on a turntable: the Middlebury temple with its poses mixed up keeps 29-38 % of its
  matches within 2 px (and still triangulates 387 points at 0.68 px), a rightly posed varied plant
  37-49 % (its table's and pot's round outlines match along themselves, off the true lines);
- rays that meet at the poses do not prove the intrinsics: on the Middlebury temple (8 neighbouring
  views) a focal length 0.7x the true one still triangulates at 0.4 px. Checking the views' own
  relative rotations (essential matrix per pair) against the poses' told 0.7x apart on the temple
  (ratio 0.73) but not on a turntable plant (0.14-0.73 with the right focal length: a small object
  far away leaves the rotation ambiguous), so it is not used; the turntable's own checks (table
  level, masks against points, silhouettes) remain.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap, see host.sfm)
import numpy as np
import pycolmap
import structlog

from agent.errors import ReconstructionError
from host.sfm.colmap import verified_pairs
from host.sfm.model import SfmOptions

__all__ = ["drop_poorly_fitting_points", "epipolar_agreement", "known_pose_model", "prior_model"]

log = structlog.get_logger()

EPIPOLAR_TOLERANCE_PX = 2.0


def known_pose_model(
    database: Path,
    image_dir: Path,
    work_dir: Path,
    poses: Mapping[str, np.ndarray],
    options: SfmOptions,
) -> pycolmap.Reconstruction:
    """The sparse model of the module doc; raises ``ReconstructionError`` (sfm/mapping) when most
    points fit the poses badly or too few points remain. The intrinsics are not proven by it: callers
    that can afford free mapping as a check (a well-textured object) keep it (host.turntable)."""
    share, matches = epipolar_agreement(database, poses)
    model = prior_model(database, image_dir, work_dir, poses, options.seed, options.num_threads)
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
        epipolar_share=round(share, 4),
        checked_matches=matches,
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


def epipolar_agreement(database: Path, poses: Mapping[str, np.ndarray]) -> tuple[float, int]:
    """(share of the verified inlier matches of all pairs within ``EPIPOLAR_TOLERANCE_PX`` of the
    epipolar line the known poses put them on, in both views; how many matches were checked)."""
    close, total = 0, 0
    with pycolmap.Database.open(database) as db:
        cameras = {camera.camera_id: camera.calibration_matrix() for camera in db.read_all_cameras()}
        images = {image.image_id: image for image in db.read_all_images() if image.name in poses}
        keypoints = {i: db.read_keypoints(i)[:, :2].astype(np.float64) for i in images}
        for first, second, inliers in verified_pairs(db, sorted(images)):
            fundamental = _fundamental(
                np.asarray(poses[images[first].name]),
                np.asarray(poses[images[second].name]),
                cameras[images[first].camera_id],
                cameras[images[second].camera_id],
            )
            distance = _epipolar_distance(
                fundamental, keypoints[first][inliers[:, 0]], keypoints[second][inliers[:, 1]]
            )
            close += int((distance <= EPIPOLAR_TOLERANCE_PX).sum())
            total += len(inliers)
    return (close / total if total else 1.0), total


def _fundamental(first: np.ndarray, second: np.ndarray, k_first: np.ndarray, k_second: np.ndarray):
    """F with x2^T F x1 = 0 for pixels of two views with cam_from_world poses ``first``, ``second``."""
    relative = second @ np.linalg.inv(first)
    t = relative[:3, 3]
    cross = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return np.linalg.inv(k_second).T @ cross @ relative[:3, :3] @ np.linalg.inv(k_first)


def _epipolar_distance(fundamental: np.ndarray, first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """Per match, the larger of the two point-to-epipolar-line distances (pixels)."""
    one = np.column_stack([first, np.ones(len(first))])
    two = np.column_stack([second, np.ones(len(second))])
    lines_in_second = one @ fundamental.T
    lines_in_first = two @ fundamental
    residual = np.abs(np.sum(two * lines_in_second, axis=1))
    return np.maximum(
        residual / np.maximum(np.hypot(lines_in_second[:, 0], lines_in_second[:, 1]), 1e-12),
        residual / np.maximum(np.hypot(lines_in_first[:, 0], lines_in_first[:, 1]), 1e-12),
    )


def drop_poorly_fitting_points(model: pycolmap.Reconstruction, max_error_px: float) -> int:
    """Deletes the points whose mean reprojection error exceeds ``max_error_px``: with the poses held,
    a wrong match (repeated texture along the epipolar line) cannot pull a camera, it only leaves a
    point that fits its rays badly. Returns how many were deleted."""
    bad = [point_id for point_id, point in model.points3D.items() if point.error > max_error_px]
    for point_id in bad:
        model.delete_point3D(point_id)
    return len(bad)


def prior_model(
    database: Path,
    image_dir: Path,
    work_dir: Path,
    prior_poses: Mapping[str, np.ndarray],
    seed: int = 0,
    num_threads: int = -1,
) -> pycolmap.Reconstruction:
    """Points triangulated from the verified matches with the cameras held at their prior poses.
    COLMAP's triangulation draws its RANSAC samples from ``seed`` (its default, -1, seeds from the
    clock: the same pose-less sweep gave 888 and 890 track observations, seed 3014)."""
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
    options.random_seed = seed
    options.num_threads = num_threads
    out_dir = work_dir / "prior_model"
    out_dir.mkdir(exist_ok=True)
    return pycolmap.triangulate_points(reconstruction, database, image_dir, out_dir, options=options)
