"""Camera geometry of SfM results: centres, similarity fits, turntable poses, Middlebury truth."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2  # noqa: F401  (must be imported before pycolmap, see host.sfm)
import numpy as np
import structlog

from agent.errors import ReconstructionError
from host.sfm.model import SfmResult, Similarity

log = structlog.get_logger()


def camera_centre(cam_from_world: np.ndarray) -> np.ndarray:
    """Camera centre in world coordinates: -R^T t."""
    rotation, translation = cam_from_world[:3, :3], cam_from_world[:3, 3]
    return -rotation.T @ translation


def similarity_fit(source: np.ndarray, target: np.ndarray) -> Similarity:
    """Least-squares similarity taking ``source`` points onto ``target`` (Umeyama's closed form)."""
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if source.shape != target.shape or len(source) < 3:
        raise ReconstructionError(
            f"alignment: need >= 3 matching points, got {source.shape} / {target.shape}"
        )
    mean_s, mean_t = source.mean(axis=0), target.mean(axis=0)
    ds, dt = source - mean_s, target - mean_t
    covariance = dt.T @ ds / len(source)
    u, singular, vt = np.linalg.svd(covariance)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rotation = u @ sign @ vt
    variance = (ds**2).sum() / len(source)
    if variance <= 0:
        raise ReconstructionError("alignment: source camera centres coincide")
    scale = float(np.trace(np.diag(singular) @ sign) / variance)
    translation = mean_t - scale * rotation @ mean_s
    fit = Similarity(scale, rotation, translation)
    fit.residuals = np.linalg.norm(fit.apply(source) - target, axis=1)
    return fit


def turntable_cam_from_table(
    cam_from_world_at_zero: np.ndarray, angle_deg: float, axis: Sequence[float] = (0.0, 0.0, 1.0)
) -> np.ndarray:
    """Pose of the fixed camera relative to the turntable after the table turned by ``angle_deg``.

    A point fixed to the table at ``X`` (table frame = world frame at angle 0) sits at ``R_axis(a) X``
    in the world after a turn by ``a`` (right-handed about ``axis``), so the camera sees it through
    ``cam_from_world_at_zero @ R_axis(a)``.
    """
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    turn = np.eye(4)
    turn[:3, :3] = cv2.Rodrigues(axis * math.radians(angle_deg))[0]
    return np.asarray(cam_from_world_at_zero, dtype=np.float64) @ turn


def load_middlebury_cameras(par_file: Path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Read a Middlebury ``*_par.txt``: returns ({name: K}, {name: cam_from_world 4x4})."""
    lines = Path(par_file).read_text().split("\n")
    calibrations, poses = {}, {}
    for line in lines[1:]:  # first line is the image count
        fields = line.split()
        if len(fields) != 22:
            continue
        values = np.array([float(v) for v in fields[1:]])
        pose = np.eye(4)
        pose[:3, :3] = values[9:18].reshape(3, 3)
        pose[:3, 3] = values[18:21]
        calibrations[fields[0]] = values[:9].reshape(3, 3)
        poses[fields[0]] = pose
    if not poses:
        raise ReconstructionError(f"cameras: no camera lines in {par_file}")
    return calibrations, poses


def centre_errors(result: SfmResult, truth_cam_from_world: Mapping[str, np.ndarray]) -> dict:
    """Camera-centre error of a model against ground-truth poses after a similarity alignment
    (so that the model's frame and scale do not matter)."""
    names = [n for n in result.registered_names if n in truth_cam_from_world]
    estimated = np.array([camera_centre(result.cam_from_world[n]) for n in names])
    truth = np.array([camera_centre(truth_cam_from_world[n]) for n in names])
    fit = similarity_fit(estimated, truth)
    distance = float(np.linalg.norm(truth - truth.mean(axis=0), axis=1).mean())
    return {
        "compared": len(names),
        "mean_m": float(fit.residuals.mean()),
        "median_m": float(np.median(fit.residuals)),
        "max_m": float(fit.residuals.max()),
        "per_image_m": dict(zip(names, fit.residuals.tolist(), strict=True)),
        "ring_radius_m": distance,
    }
