"""Rectification and reprojection: a rectified pair's Q, disparity to coloured points in metres."""

from __future__ import annotations

import cv2
import numpy as np
import structlog

from agent.errors import ReconstructionError
from host.stereo.params import DEFAULT_DEPTH_RANGE_M

log = structlog.get_logger()


def rectify_pair(left: np.ndarray, right: np.ndarray, calibration: dict, maps=None):
    """Rectified (left, right) using a stereo calibration record from ``host.calibration``."""
    from host.calibration import rectification_maps

    size = tuple(calibration["image_size"])
    if (left.shape[1], left.shape[0]) != size or (right.shape[1], right.shape[0]) != size:
        raise ReconstructionError(
            f"stereo: images are {left.shape[1]}x{left.shape[0]}, calibration is for {size[0]}x{size[1]}"
        )
    left_x, left_y, right_x, right_y = maps or rectification_maps(calibration)
    return (
        cv2.remap(left, left_x, left_y, cv2.INTER_LINEAR),
        cv2.remap(right, right_x, right_y, cv2.INTER_LINEAR),
    )


def q_from_rectified(
    fx: float, cx: float, cy: float, baseline_m: float, cx_right: float | None = None
) -> np.ndarray:
    """Q of an already rectified pair (as cv2.stereoRectify builds it with CALIB_ZERO_DISPARITY)."""
    cx_right = cx if cx_right is None else cx_right
    return np.array(
        [
            [1, 0, 0, -cx],
            [0, 1, 0, -cy],
            [0, 0, 0, fx],
            [0, 0, 1.0 / baseline_m, -(cx - cx_right) / baseline_m],
        ],
        dtype=np.float64,
    )


def _disparity_interval(q: np.ndarray, depth_range_m) -> tuple[float, float] | None:
    """The disparities whose depth lies in ``depth_range_m`` for a Q of the rectified form (Z = Q[2,3]
    / (Q[3,2] d + Q[3,3]), X and Y not feeding Z or W); None for any other Q."""
    q = np.asarray(q, np.float64)
    if q.shape != (4, 4) or np.any(q[2, :3] != 0) or np.any(q[3, :2] != 0):
        return None
    focal, inverse_baseline, offset = q[2, 3], q[3, 2], q[3, 3]
    low, high = float(depth_range_m[0]), float(depth_range_m[1])
    if not (focal > 0 and inverse_baseline > 0 and 0 < low <= high):
        return None
    smallest = (focal / high - offset) / inverse_baseline if np.isfinite(high) else -offset / inverse_baseline
    return smallest, (focal / low - offset) / inverse_baseline


def disparity_to_points(
    disparity: np.ndarray,
    valid: np.ndarray,
    q: np.ndarray,
    colors: np.ndarray | None = None,
    depth_range_m=DEFAULT_DEPTH_RANGE_M,
):
    """(points (N, 3) metres, colours (N, 3) RGB uint8 or None, pixels (N, 2) as row, col) of the valid
    pixels whose depth lies in ``depth_range_m``: [X Y Z W] = Q [x y d 1].

    With a rectified Q the depth range is a disparity interval: only the pixels inside it are
    reprojected (``cv2.perspectiveTransform`` on the kept points), not the whole image."""
    q = np.asarray(q, np.float64)
    interval = _disparity_interval(q, depth_range_m)
    if interval is None:
        return _disparity_to_points_any_q(disparity, valid, q, colors, depth_range_m)
    pad = 1e-4 * max(abs(interval[0]), abs(interval[1]), 1.0)  # the exact depth test below decides
    low, high = np.float32(interval[0] - pad), np.float32(interval[1] + pad)  # (float64 bounds upcast)
    with np.errstate(invalid="ignore"):
        candidate = valid & (disparity >= low) & (disparity <= high)
    flat = np.flatnonzero(candidate)  # flat indices + take: ~10x faster than 2-D nonzero and masks
    rows, cols = np.divmod(flat.astype(np.int32), np.int32(disparity.shape[1]))
    xyd = np.stack(
        [cols.astype(np.float32), rows.astype(np.float32), disparity.reshape(-1).take(flat)], axis=1
    )
    points = (
        cv2.perspectiveTransform(xyd[:, None, :], q).reshape(-1, 3)
        if flat.size
        else np.zeros((0, 3), np.float32)
    )
    depth = points[:, 2]
    exact = np.isfinite(depth) & (depth >= depth_range_m[0]) & (depth <= depth_range_m[1])
    if not exact.all():
        points, flat, rows, cols = points[exact], flat[exact], rows[exact], cols[exact]
    pixels = np.empty((flat.size, 2), rows.dtype)
    pixels[:, 0], pixels[:, 1] = rows, cols
    return points, _point_colours(colors, flat), pixels


def _point_colours(colors: np.ndarray | None, flat: np.ndarray) -> np.ndarray | None:
    """RGB of the pixels at ``flat`` indices of a BGR (or grey) image."""
    if colors is None:
        return None
    code = cv2.COLOR_GRAY2RGB if colors.ndim == 2 else cv2.COLOR_BGR2RGB
    return np.take(cv2.cvtColor(colors, code).reshape(-1, 3), flat, axis=0)


def _disparity_to_points_any_q(disparity, valid, q, colors, depth_range_m):
    """The whole-image path for a Q of any form."""
    safe = np.where(valid, disparity, np.float32(1.0)).astype(np.float32)
    xyz = cv2.reprojectImageTo3D(safe, q)
    depth = xyz[..., 2]
    keep = valid & np.isfinite(depth) & (depth >= depth_range_m[0]) & (depth <= depth_range_m[1])
    flat = np.flatnonzero(keep)
    rows, cols = np.divmod(flat, disparity.shape[1])
    return xyz.reshape(-1, 3)[flat], _point_colours(colors, flat), np.stack([rows, cols], axis=1)
