"""Bundle adjustment of a pose-less turntable sweep on its rig: every camera is the one camera turned
about one axis by the plan's angle, so a model of N views has three pose unknowns, not 6N.

A pose-less run knows its table angles but not the camera's pose relative to the axis (the rig,
host.scale.TurntableRig: the axis direction in the camera, two angles, and the direction of the axis'
closest point about it, one; the distance fixes the scale). Free incremental mapping ignores that and
on a weakly textured plant registers a handful of views (varied seeds 3004, 3005: 2 and 4 of 24), and
the rig fitted to the two-view matches alone stays a fraction of a degree off, enough to leave the
points it triangulates over 1 px off their features. Here the rig's three angles and the points are
adjusted together on the reprojection error of every track (Cauchy loss: a wrong match pulls little),
with the poses the rig and the angles give; the tracks are then triangulated again on the adjusted
rig (tracks the old rig broke join up), twice at most.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import cv2  # noqa: F401  (must be imported before pycolmap, see host.sfm)
import numpy as np
import pycolmap
import structlog

from host.sfm.geometry import turntable_cam_from_table

__all__ = ["RigTracks", "adjust_rig", "rig_adjustment_problems", "rig_tracks"]

log = structlog.get_logger()

MAX_OBSERVATIONS = 20000  # tracks beyond this are subsampled: three unknowns need few of them


@dataclass
class RigTracks:
    """The observations of a model triangulated on a rig: per observation the view's table angle
    (radians), the point's index and the pixel (COLMAP's, centres at +0.5); the points' start."""

    angles: np.ndarray
    point_index: np.ndarray
    pixels: np.ndarray
    points: np.ndarray

    @property
    def observations(self) -> int:
        return len(self.angles)


def rig_tracks(model: pycolmap.Reconstruction, angles_deg: Mapping[str, float], seed: int = 0) -> RigTracks:
    """The tracks of ``model`` (world = the table frame of the rig it was triangulated on)."""
    angle_of = {i: math.radians(float(angles_deg[model.images[i].name])) for i in model.reg_image_ids()}
    angles, index, pixels, points = [], [], [], []
    for k, point in enumerate(model.points3D.values()):
        points.append(point.xyz)
        for element in point.track.elements:
            image = model.images[element.image_id]
            angles.append(angle_of[element.image_id])
            index.append(k)
            pixels.append(image.points2D[element.point2D_idx].xy)
    tracks = RigTracks(
        np.asarray(angles, np.float64),
        np.asarray(index, np.int64),
        np.asarray(pixels, np.float64).reshape(-1, 2),
        np.asarray(points, np.float64).reshape(-1, 3),
    )
    return _subsampled(tracks, MAX_OBSERVATIONS, seed)


def _subsampled(tracks: RigTracks, limit: int, seed: int) -> RigTracks:
    """Whole tracks drawn at random until about ``limit`` observations remain."""
    if tracks.observations <= limit or len(tracks.points) == 0:
        return tracks
    keep_share = limit / tracks.observations
    rng = np.random.default_rng(seed)
    kept = np.flatnonzero(rng.random(len(tracks.points)) < keep_share)
    renumber = np.full(len(tracks.points), -1)
    renumber[kept] = np.arange(len(kept))
    rows = renumber[tracks.point_index] >= 0
    return RigTracks(
        tracks.angles[rows], renumber[tracks.point_index[rows]], tracks.pixels[rows], tracks.points[kept]
    )


def _poses(params: np.ndarray, distance: float, angles: np.ndarray) -> np.ndarray:
    """(len(angles), 3, 4) cam_from_table of every distinct angle for rig parameters ``params``."""
    from host.scale import rig_from_params

    pose0 = rig_from_params(params, distance)
    return np.array([turntable_cam_from_table(pose0, math.degrees(a))[:3, :] for a in angles])


def _project(poses: np.ndarray, points: np.ndarray, matrix: np.ndarray):
    """(pixels, camera-frame points) of ``points[i]`` seen by ``poses[i]`` (3x4 each)."""
    cam = np.einsum("nij,nj->ni", poses[:, :, :3], points) + poses[:, :, 3]
    depth = np.where(np.abs(cam[:, 2]) > 1e-9, cam[:, 2], 1e-9)
    uv = np.column_stack([cam[:, 0] / depth, cam[:, 1] / depth]) * [matrix[0, 0], matrix[1, 1]]
    return uv + [matrix[0, 2], matrix[1, 2]], cam


def _refined_points(poses, tracks: RigTracks, matrix, loss_scale_px: float, iterations: int = 6):
    """Every point moved to its best fit on the given poses (``poses[i]`` the pose of observation
    i): Gauss-Newton steps on all points at once, Cauchy-weighted, from the tracks' points."""
    points = tracks.points.copy()
    count = len(points)
    for _ in range(iterations):
        uv, cam = _project(poses, points[tracks.point_index], matrix)
        residual = uv - tracks.pixels
        z = np.where(np.abs(cam[:, 2]) > 1e-9, cam[:, 2], 1e-9)
        d_uv_d_cam = np.zeros((len(z), 2, 3))
        d_uv_d_cam[:, 0, 0] = matrix[0, 0] / z
        d_uv_d_cam[:, 0, 2] = -matrix[0, 0] * cam[:, 0] / z**2
        d_uv_d_cam[:, 1, 1] = matrix[1, 1] / z
        d_uv_d_cam[:, 1, 2] = -matrix[1, 1] * cam[:, 1] / z**2
        jacobian = d_uv_d_cam @ poses[:, :, :3]  # (n, 2, 3): pixel by table-frame point
        weight = 1.0 / (1.0 + np.sum(residual**2, axis=1) / loss_scale_px**2)  # Cauchy IRLS
        normal = np.einsum("n,nki,nkj->nij", weight, jacobian, jacobian)
        gradient = np.einsum("n,nki,nk->ni", weight, jacobian, residual)
        hessian = np.zeros((count, 3, 3))
        rhs = np.zeros((count, 3))
        np.add.at(hessian, tracks.point_index, normal)
        np.add.at(rhs, tracks.point_index, gradient)
        hessian += np.eye(3) * 1e-9 * np.trace(hessian, axis1=1, axis2=2)[:, None, None].clip(1e-12)
        points -= np.linalg.solve(hessian, rhs[:, :, None])[:, :, 0]
    return points


def _rig_residuals(params, tracks: RigTracks, distinct, view_of, distance, matrix, loss_scale_px):
    """Reprojection residuals (u then v) of the tracks with the rig ``params`` and each point at its
    best fit on the poses they give: the points are projected out, three unknowns remain."""
    poses = _poses(params, distance, distinct)[view_of]
    points = _refined_points(poses, tracks, matrix, loss_scale_px)
    uv, _ = _project(poses, points[tracks.point_index], matrix)
    residual = uv - tracks.pixels
    return np.concatenate([residual[:, 0], residual[:, 1]])


def adjust_rig(
    params: np.ndarray,
    distance: float,
    tracks: RigTracks,
    matrix: np.ndarray,
    loss_scale_px: float = 1.0,
    max_evaluations: int = 40,
) -> tuple[np.ndarray, dict]:
    """Rig parameters (host.scale.rig_params) that minimise the Cauchy-robust reprojection error of
    ``tracks`` with the poses the rig and the angles give, each point at its best fit on them
    (variable projection: a search in three unknowns, the points solved inside it); ``matrix`` in
    COLMAP's pixel convention (centres at +0.5). Returns (parameters, figures: rms before and after
    over the observations within 2 px, their share, the axis' change in degrees)."""
    from scipy.optimize import least_squares

    distinct, view_of = np.unique(tracks.angles, return_inverse=True)
    params = np.asarray(params, np.float64)
    args = (tracks, distinct, view_of, distance, matrix)
    before = _rig_residuals(params, *args, loss_scale_px)
    x, evaluations = params, 0
    # a rig a degree off leaves most points several pixels off: a wide loss first lets them all pull,
    # the narrow one last keeps the wrong matches from doing so
    for scale in (8.0 * loss_scale_px, 2.0 * loss_scale_px, loss_scale_px):
        fit = least_squares(
            _rig_residuals,
            x,
            args=(*args, scale),
            loss="cauchy",
            f_scale=scale,
            diff_step=1e-6,
            x_scale=1e-3,
            max_nfev=max_evaluations,
        )
        x, evaluations = fit.x, evaluations + int(fit.nfev)
    after = _rig_residuals(x, *args, loss_scale_px)
    figures = {
        "observations": tracks.observations,
        "points": len(tracks.points),
        "rms_before_px": _inlier_rms(before),
        "rms_after_px": _inlier_rms(after),
        "within_2px_before": _share_within(before),
        "within_2px_after": _share_within(after),
        "axis_change_deg": _axis_change_deg(params, x, distance),
        "evaluations": evaluations,
    }
    log.info("turntable rig adjusted on the tracks", stage="sfm", **figures)
    return x, figures


def _pixel_errors(residuals: np.ndarray) -> np.ndarray:
    half = len(residuals) // 2
    return np.hypot(residuals[:half], residuals[half:])


def _inlier_rms(residuals: np.ndarray) -> float:
    errors = _pixel_errors(residuals)
    inliers = errors[errors < 2.0]
    return round(float(np.sqrt(np.mean(inliers**2))), 4) if len(inliers) else math.inf


def _share_within(residuals: np.ndarray) -> float:
    errors = _pixel_errors(residuals)
    return round(float(np.mean(errors < 2.0)), 4) if len(errors) else 0.0


def _axis_change_deg(before: np.ndarray, after: np.ndarray, distance: float) -> float:
    from host.scale import rig_from_params

    u0 = rig_from_params(before, distance)[:3, 2]
    u1 = rig_from_params(after, distance)[:3, 2]
    return round(math.degrees(math.acos(float(np.clip(u0 @ u1, -1.0, 1.0)))), 4)


def model_on_adjusted_rig(rig, triangulate, angles_deg: Mapping[str, float], rounds: int = 2):
    """(rig, model, figures of the last adjustment): ``triangulate(rig)`` builds the model of the
    tracks on a rig's poses; the rig is adjusted on it (``adjust_rig``) and the tracks triangulated
    again on the adjusted one, ``rounds`` times at most (until the axis moves by less than 0.01 deg).
    The rig's source becomes "tracks"."""
    from dataclasses import replace

    from host.scale import rig_from_params, rig_params

    start = rig_params(rig.cam_from_table_at_zero)
    model = triangulate(rig)
    figures: dict = {}
    for round_ in range(rounds):
        if model.num_points3D() < 10:
            break
        camera = next(iter(model.cameras.values()))
        tracks = rig_tracks(model, angles_deg)
        params, last = adjust_rig(
            rig_params(rig.cam_from_table_at_zero), rig.distance, tracks, camera.calibration_matrix()
        )
        # what the rounds did together: the first one's start, the last one's end
        figures = {**last, **{k: v for k, v in figures.items() if "_before" in k}}
        figures.update(rounds=round_ + 1, axis_change_deg=_axis_change_deg(start, params, rig.distance))
        pose = rig_from_params(params, rig.distance)
        rig = replace(rig, cam_from_table_at_zero=pose, axis_in_camera=pose[:3, 2].copy(), source="tracks")
        model = triangulate(rig)
        if last["axis_change_deg"] < 0.01:
            break
    return rig, model, figures


# A rig the tracks support leaves most of their observations within 2 px (wrong matches, which stay
# off, are the rest); a rig they do not leaves most of them off, or the inliers spread to the 2 px cut
MIN_TRACK_SHARE_WITHIN_2PX = 0.5
MAX_TRACK_INLIER_RMS_PX = 0.9


def rig_adjustment_problems(figures: Mapping[str, float]) -> list[str]:
    """The quality lines of a pose-less model rebuilt on its rig adjusted on the tracks: none when the
    tracks support the rig (``figures`` from ``adjust_rig``)."""
    problems = []
    share, rms = figures.get("within_2px_after", 0.0), figures.get("rms_after_px", math.inf)
    if share < MIN_TRACK_SHARE_WITHIN_2PX:
        problems.append(
            f"mapping: only {share:.0%} of the tracks' observations lie within 2 px of the rig adjusted "
            f"on them (< {MIN_TRACK_SHARE_WITHIN_2PX:.0%}): the rig is weakly supported by the matches"
        )
    if rms > MAX_TRACK_INLIER_RMS_PX:
        problems.append(
            f"mapping: the tracks' inliers are {rms:.2f} px rms off the rig adjusted on them "
            f"(> {MAX_TRACK_INLIER_RMS_PX} px): the rig fits them loosely"
        )
    return problems
