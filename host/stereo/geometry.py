"""Rectification and reprojection: a rectified pair's Q, disparity to coloured points in metres."""

from __future__ import annotations

import functools

import cv2
import numpy as np
import structlog

from agent.errors import ReconstructionError
from host.stereo.params import DEFAULT_DEPTH_RANGE_M

log = structlog.get_logger()


def stereo_maps(calibration: dict) -> tuple[np.ndarray, ...]:
    """Rectification maps of a calibration record in OpenCV's fixed-point form (CV_16SC2 + CV_16UC1,
    1/32 px), built once per rig: ``cv2.remap`` reads them about twice as fast as float maps."""
    from host.calibration import rectification_maps

    left_x, left_y, right_x, right_y = rectification_maps(calibration)
    return (
        *cv2.convertMaps(left_x, left_y, cv2.CV_16SC2),
        *cv2.convertMaps(right_x, right_y, cv2.CV_16SC2),
    )


def rectify_pair(left: np.ndarray, right: np.ndarray, calibration: dict, maps=None, grey_right: bool = False):
    """Rectified (left, right) using a stereo calibration record from ``host.calibration``; ``maps``
    from ``stereo_maps`` (or float maps from ``rectification_maps``). ``grey_right`` turns the right
    view grey before remapping it (it is only matched, never coloured): a third of the work."""
    size = tuple(calibration["image_size"])
    if (left.shape[1], left.shape[0]) != size or (right.shape[1], right.shape[0]) != size:
        raise ReconstructionError(
            f"stereo: images are {left.shape[1]}x{left.shape[0]}, calibration is for {size[0]}x{size[1]}"
        )
    left_1, left_2, right_1, right_2 = maps or stereo_maps(calibration)
    if grey_right and right.ndim == 3:
        right = cv2.cvtColor(right, cv2.COLOR_BGR2GRAY)
    return (
        cv2.remap(left, left_1, left_2, cv2.INTER_LINEAR),
        cv2.remap(right, right_1, right_2, cv2.INTER_LINEAR),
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
    if _axis_aligned(q) and np.count_nonzero(candidate) * 2 > candidate.size:
        return _dense_points(disparity, candidate, q, colors, depth_range_m)
    flat = np.flatnonzero(candidate)  # flat indices + take: ~10x faster than 2-D nonzero and masks
    rows, cols = np.divmod(flat.astype(np.int32), np.int32(disparity.shape[1]))
    xyd = np.empty((flat.size, 1, 3), np.float32)  # filled column by column: np.stack is 2x slower
    xyd[:, 0, 0], xyd[:, 0, 1], xyd[:, 0, 2] = cols, rows, disparity.reshape(-1).take(flat)
    points = cv2.perspectiveTransform(xyd, q).reshape(-1, 3) if flat.size else np.zeros((0, 3), np.float32)
    depth = points[:, 2]
    exact = np.isfinite(depth) & (depth >= depth_range_m[0]) & (depth <= depth_range_m[1])
    if not exact.all():
        points, flat, rows, cols = points[exact], flat[exact], rows[exact], cols[exact]
    pixels = np.empty((flat.size, 2), rows.dtype)
    pixels[:, 0], pixels[:, 1] = rows, cols
    return points, _point_colours(colors, flat), pixels


def _axis_aligned(q: np.ndarray) -> bool:
    """X depends on x and Y on y alone (besides W): the Q of every rectified pair."""
    return bool(q[0, 1] == 0 and q[0, 2] == 0 and q[1, 0] == 0 and q[1, 2] == 0)


def _dense_points(disparity, candidate, q, colors, depth_range_m):
    """The whole-image path for a rectified Q when most pixels are kept (a filled map): X, Y, Z as
    image-sized float32 planes from broadcast row and column terms, interleaved by ``cv2.merge``,
    gathered only where some pixel is dropped (no per-point coordinate arrays)."""
    height, width = disparity.shape
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse_w = np.float32(1.0) / (disparity * np.float32(q[3, 2]) + np.float32(q[3, 3]))
        x_term = (np.arange(width, dtype=np.float32) * np.float32(q[0, 0]) + np.float32(q[0, 3]))[None, :]
        y_term = (np.arange(height, dtype=np.float32) * np.float32(q[1, 1]) + np.float32(q[1, 3]))[:, None]
        depth = inverse_w * np.float32(q[2, 3])
        keep = candidate & np.isfinite(depth) & (depth >= depth_range_m[0]) & (depth <= depth_range_m[1])
        xyz = cv2.merge([x_term * inverse_w, y_term * inverse_w, depth]).reshape(-1, 3)
    grid = _pixel_grid(height, width)
    if keep.all():
        flat, points, pixels = None, xyz, grid.reshape(-1, 2)
    else:
        flat = np.flatnonzero(keep)
        points, pixels = np.take(xyz, flat, axis=0), np.take(grid.reshape(-1, 2), flat, axis=0)
    if colors is None:
        return points, None, pixels
    code = cv2.COLOR_GRAY2RGB if colors.ndim == 2 else cv2.COLOR_BGR2RGB
    rgb = cv2.cvtColor(colors, code).reshape(-1, 3)
    return points, (rgb if flat is None else np.take(rgb, flat, axis=0)), pixels


@functools.lru_cache(maxsize=4)
def _pixel_grid(height: int, width: int) -> np.ndarray:
    """(row, col) int32 of every pixel, (H, W, 2), read-only: the same for every pair of a size, so
    it is built once (7 MB at 1280x720) and a fully kept map returns a view of it as its pixels."""
    grid = np.empty((height, width, 2), np.int32)
    grid[..., 0] = np.arange(height, dtype=np.int32)[:, None]
    grid[..., 1] = np.arange(width, dtype=np.int32)[None, :]
    grid.flags.writeable = False
    return grid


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
