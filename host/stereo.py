"""Stereo reconstruction: rectify, SGBM both ways, filter, fill, reproject, write a coloured cloud.

Steps, as the gantry and field rigs do them:

1. **Rectify** the pair with the calibration's maps (``host.calibration``); frames that a simulated
   or factory-rectified camera publishes (metadata ``stereo.rectified``) are used as they are.
2. **Parameters from the rig**: the depth range of interest and ``f * B`` give the disparity range
   (``d = f B / z``): minDisparity = floor(f B / z_max), numDisparities = the span up to f B / z_min
   rounded up to 16. The block size comes from the image's texture (fraction of pixels with a strong
   gradient): fine texture takes a small block, bland surfaces a larger one.
3. **SGBM** (3-way mode, grey images, P1/P2 = 8/32 x block area) left-to-right and right-to-left
   (the right view is matched as the mirrored problem; both views are padded on the left so that
   SGBM does not give up on the first minDisparity + numDisparities columns), then a **left-right
   consistency check** (|d_L(x) - d_R(x - d_L)| <= 1 px; above 0.5 MP the right view is matched at
   half resolution with a 2 px tolerance, which rejects the same mismatches at 1/8 of the cost),
   **speckle filtering** (small disconnected disparity islands removed) and a **median filter** on
   the valid pixels. This is the "raw" disparity: sparse, with the invalid pixels marked. Without a
   depth range the search is estimated from a coarse match of the pair (``estimate_disparity_range``).
4. **Hole filling** by a multi-level mean filter over integral images: starting from a large window
   and halving it down to 3x3, every invalid pixel takes the mean of the valid disparities in its
   window, so the finest window that sees valid neighbours wins. The result is 100 % dense.
5. **Reprojection** with the rectified Q to metres in the rectified left camera frame, a depth cut
   (the field rig kept 0.002-0.8 m), a coloured PLY (``host.cloud.write_ply``) and a false-colour
   disparity PNG.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import structlog

from agent.errors import ReconstructionError, StorageError
from host.cloud import write_ply
from host.runs import file_safe

log = structlog.get_logger()

DEFAULT_DEPTH_RANGE_M = (0.002, 0.8)  # the field rig's cut


# ---------------------------------------------------------------------------------------- parameters
@dataclass
class StereoParams:
    """SGBM and post-filter settings. Disparities in pixels."""

    min_disparity: int
    num_disparities: int  # multiple of 16
    block_size: int = 5  # odd
    uniqueness_ratio: int = 10
    lr_max_diff: float = 1.0  # left-right check tolerance, px
    speckle_size: int = 0  # max area (px) of a speckle island; 0 = from the image size
    speckle_range: float = 2.0  # disparity step (px) that separates islands
    median_size: int = 5  # 3 or 5 (OpenCV float median), 0 = off
    fill_max_window: int = 0  # largest hole-filling window; 0 = one spanning the image
    mode: int = cv2.STEREO_SGBM_MODE_SGBM_3WAY
    lr_check: str = "auto"  # "full", "half" (right view matched at half resolution) or "auto"
    pre_filter_cap: int = 63
    channels: int = 1  # images are matched in grey

    def __post_init__(self):
        if self.num_disparities <= 0 or self.num_disparities % 16:
            raise ValueError(f"num_disparities must be a positive multiple of 16, got {self.num_disparities}")
        if self.block_size < 1 or self.block_size % 2 == 0:
            raise ValueError(f"block_size must be odd, got {self.block_size}")
        if self.median_size not in (0, 3, 5):
            raise ValueError("median_size must be 0, 3 or 5")
        if self.lr_check not in ("auto", "full", "half"):
            raise ValueError("lr_check must be 'auto', 'full' or 'half'")

    def half_right_check(self, pixels: int) -> bool:
        # the full right-view match doubles the SGBM time; above 0.5 MP the half-resolution check
        # rejects the same mismatches (Middlebury cones at 1280x720: 5.7 % vs 5.7 % bad pixels)
        return self.lr_check == "half" or (self.lr_check == "auto" and pixels >= 500_000)

    @property
    def max_disparity(self) -> int:
        return self.min_disparity + self.num_disparities - 1

    def matcher(self) -> cv2.StereoSGBM:
        area = self.channels * self.block_size**2
        return cv2.StereoSGBM_create(
            minDisparity=self.min_disparity,
            numDisparities=self.num_disparities,
            blockSize=self.block_size,
            P1=8 * area,
            P2=32 * area,
            disp12MaxDiff=-1,  # our own LR check replaces OpenCV's
            preFilterCap=self.pre_filter_cap,
            uniquenessRatio=self.uniqueness_ratio,
            speckleWindowSize=0,
            speckleRange=0,
            mode=self.mode,
        )


def disparity_range_for_rig(
    focal_px: float, baseline_m: float, depth_min_m: float, depth_max_m: float, max_disparities: int = 512
) -> tuple[int, int]:
    """(minDisparity, numDisparities) covering depths depth_min_m..depth_max_m (d = f B / z)."""
    if focal_px <= 0 or baseline_m <= 0 or not 0 < depth_min_m < depth_max_m:
        raise ReconstructionError(
            f"stereo: bad rig geometry f={focal_px} px, B={baseline_m} m, depth {depth_min_m}-{depth_max_m} m"
        )
    focal_baseline = focal_px * baseline_m
    low = int(np.floor(focal_baseline / depth_max_m))
    high = int(np.ceil(focal_baseline / depth_min_m))
    count = min(int(np.ceil((high - low + 1) / 16.0)) * 16, max_disparities)
    return low, count


def texture_block_size(gray: np.ndarray) -> int:
    """SGBM block size from texture: the share of pixels with a clear intensity gradient."""
    gray = gray if gray.ndim == 2 else cv2.cvtColor(gray, cv2.COLOR_BGR2GRAY)
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
    textured = float(np.mean(np.hypot(gx, gy) > 40.0))  # ~10 grey levels per pixel
    if textured > 0.35:
        return 3
    if textured > 0.15:
        return 5
    if textured > 0.05:
        return 7
    return 9


def params_for_range(left: np.ndarray, min_disparity: int, num_disparities: int, **overrides) -> StereoParams:
    num_disparities = int(np.ceil(num_disparities / 16.0)) * 16
    settings = {"block_size": texture_block_size(left), **overrides}
    return StereoParams(min_disparity=int(min_disparity), num_disparities=num_disparities, **settings)


def params_for_rig(
    left: np.ndarray,
    focal_px: float,
    baseline_m: float,
    depth_range_m: tuple[float, float] = (0.2, 0.8),
    **overrides,
) -> StereoParams:
    low, count = disparity_range_for_rig(focal_px, baseline_m, *depth_range_m)
    # the search cannot reach past the image: keep at least half of the width matchable
    count = max(16, min(count, (left.shape[1] // 2 - low) // 16 * 16))
    return params_for_range(left, low, count, **overrides)


def estimate_disparity_range(left: np.ndarray, right: np.ndarray, scale: int = 4) -> tuple[int, int]:
    """(minDisparity, numDisparities) from the pair itself, for runs that state no depth range: a
    coarse SGBM at 1/``scale`` size searching half the width, the 1st-99th percentile of what it
    finds, widened by 15 % and 16 px."""
    small_left = cv2.resize(_grey(left), None, fx=1 / scale, fy=1 / scale, interpolation=cv2.INTER_AREA)
    small_right = cv2.resize(_grey(right), None, fx=1 / scale, fy=1 / scale, interpolation=cv2.INTER_AREA)
    count = max(16, (small_left.shape[1] // 2) // 16 * 16)
    coarse = StereoParams(0, count, block_size=5, uniqueness_ratio=15)
    fixed = _sgbm_padded(coarse, small_left, small_right)
    found = fixed[fixed > 0].astype(np.float32) / 16.0 * scale
    if found.size < 0.01 * fixed.size:
        raise ReconstructionError("stereo: the pair shows no matchable texture to set the disparity range")
    low, high = np.percentile(found, [1, 99])
    low = max(0, int(np.floor(low * 0.85)) - 16)
    high = int(np.ceil(high * 1.15)) + 16
    return low, int(np.ceil((high - low + 1) / 16.0)) * 16


# ------------------------------------------------------------------------------------------ disparity
@dataclass
class DisparityResult:
    disparity: np.ndarray  # float32 px, raw (filtered, not filled); NaN where invalid
    valid: np.ndarray  # bool
    filled: np.ndarray | None = None  # float32 px, 100 % dense
    timings_s: dict = field(default_factory=dict)

    @property
    def density(self) -> float:
        return float(self.valid.mean())


def _grey(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def _sgbm_padded(params: StereoParams, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Fixed-point (x16) left disparity. SGBM gives up on the first minDisparity + numDisparities
    columns even where their match lies inside the right image (up to a fifth of a wide field
    image), so both views are padded on the left by that much and the padding is cut off again."""
    pad = max(params.min_disparity + params.num_disparities, 0)
    if pad == 0:
        return params.matcher().compute(left, right)
    padded_left = cv2.copyMakeBorder(left, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    padded_right = cv2.copyMakeBorder(right, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    return params.matcher().compute(padded_left, padded_right)[:, pad:]


def _match_both_ways(left: np.ndarray, right: np.ndarray, params: StereoParams, half_right: bool):
    """Fixed-point left disparity and float right disparity (NaN = none). The right view is matched
    as the mirrored problem (same positive disparities); ``half_right`` matches it at half
    resolution, 8x cheaper, which is enough to confirm or reject the full-resolution left result.
    Two full-size runs go in parallel threads (OpenCV releases the GIL)."""
    invalid_fixed = (params.min_disparity - 1) * 16

    def right_to_left():
        if not half_right:
            fixed = cv2.flip(_sgbm_padded(params, cv2.flip(right, 1), cv2.flip(left, 1)), 1)
            return np.where(fixed > invalid_fixed, fixed.astype(np.float32) / 16.0, np.nan)
        small_left = cv2.resize(left, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
        small_right = cv2.resize(right, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
        low = int(np.floor(params.min_disparity / 2))
        count = int(np.ceil((params.max_disparity / 2 - low + 1) / 16.0)) * 16
        half = replace(params, min_disparity=low, num_disparities=count)
        fixed = cv2.flip(_sgbm_padded(half, cv2.flip(small_right, 1), cv2.flip(small_left, 1)), 1)
        disparity = np.where(fixed > (low - 1) * 16, fixed.astype(np.float32) / 8.0, np.nan)  # x2 scale
        return cv2.resize(disparity, (left.shape[1], left.shape[0]), interpolation=cv2.INTER_NEAREST)

    if half_right:
        # SGBM_3WAY already uses every core, so the cheap half-size pass simply follows
        return _sgbm_padded(params, left, right), right_to_left()
    with ThreadPoolExecutor(max_workers=1) as pool:
        future_right = pool.submit(right_to_left)
        fixed_left = _sgbm_padded(params, left, right)
        disparity_right = future_right.result()
    return fixed_left, disparity_right


def left_right_check(
    disparity_left: np.ndarray,
    disparity_right: np.ndarray,
    valid_left: np.ndarray,
    valid_right: np.ndarray,
    max_diff: float,
) -> np.ndarray:
    """Valid mask of left disparities confirmed by the right view: d_R(x - d_L(x)) ~ d_L(x).

    The right map is sampled at x - d_L by one nearest-neighbour ``cv2.remap`` (NaN outside the image
    and where the right view has no estimate), not by fancy indexing: 5-10x faster at 1280x720."""
    height, width = disparity_left.shape
    columns = np.arange(width, dtype=np.float32)[None, :]
    map_x = np.rint(columns - np.where(valid_left, disparity_left, np.float32(0))).astype(np.float32)
    map_y = np.broadcast_to(np.arange(height, dtype=np.float32)[:, None], (height, width))
    right = np.where(valid_right, disparity_right, np.float32(np.nan)).astype(np.float32, copy=False)
    seen = cv2.remap(
        right,
        map_x,
        np.ascontiguousarray(map_y),
        cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=float("nan"),
    )
    with np.errstate(invalid="ignore"):
        return valid_left & (np.abs(seen - disparity_left) <= max_diff)


def compute_disparity(
    left: np.ndarray, right: np.ndarray, params: StereoParams, fill: bool = True
) -> DisparityResult:
    """Raw (checked, speckle- and median-filtered) disparity of a rectified pair, plus the filled map."""
    if left.shape[:2] != right.shape[:2]:
        raise ReconstructionError(f"stereo: left is {left.shape[:2]}, right is {right.shape[:2]}")
    timings = {}
    start = time.perf_counter()
    left_grey, right_grey = _grey(left), _grey(right)
    half_right = params.half_right_check(left_grey.size)
    fixed_left, disparity_right = _match_both_ways(left_grey, right_grey, params, half_right)
    timings["sgbm_s"] = time.perf_counter() - start

    start = time.perf_counter()
    invalid_fixed = (params.min_disparity - 1) * 16
    valid_left = fixed_left > invalid_fixed
    disparity_left = fixed_left.astype(np.float32) / 16.0
    tolerance = max(params.lr_max_diff, 2.0) if half_right else params.lr_max_diff
    valid = left_right_check(
        disparity_left, disparity_right, valid_left, np.isfinite(disparity_right), tolerance
    )

    # speckles: islands of similar disparity smaller than ~1/4000 of the image
    speckle_size = params.speckle_size or max(50, left_grey.size // 4000)
    checked = np.where(valid, fixed_left, invalid_fixed).astype(np.int16)
    cv2.filterSpeckles(checked, invalid_fixed, speckle_size, int(params.speckle_range * 16))
    valid &= checked > invalid_fixed

    disparity = np.where(valid, disparity_left, np.float32(params.min_disparity - 1))
    if params.median_size:
        # median over the map, kept only where the window's median is itself a valid disparity
        median = cv2.medianBlur(disparity, params.median_size)
        usable = valid & (median >= params.min_disparity)
        disparity = np.where(usable, median, disparity)
    disparity = np.where(valid, disparity, np.nan).astype(np.float32)
    timings["filter_s"] = time.perf_counter() - start

    filled = None
    if fill:
        start = time.perf_counter()
        filled = fill_disparity_holes(disparity, valid, params.fill_max_window)
        timings["fill_s"] = time.perf_counter() - start
    return DisparityResult(disparity, valid, filled, timings)


def fill_disparity_holes(disparity: np.ndarray, valid: np.ndarray, max_window: int = 0) -> np.ndarray:
    """Dense disparity by the multi-level mean filter: windows from large (``max_window``, default one
    that spans the image) halved down to 3x3; each invalid pixel gets the mean of the valid pixels in
    its window, a finer window overriding a coarser one wherever it sees valid pixels. Box sums come
    from integral images, so each level costs O(pixels) whatever its size."""
    height, width = valid.shape
    values = np.where(valid, disparity, 0).astype(np.float64)
    filled = np.where(valid, disparity, np.nan).astype(np.float32)
    if valid.all():
        return filled
    if not valid.any():
        raise ReconstructionError("stereo: no valid disparity to fill holes from")
    if max_window <= 0:
        max_window = 2 * max(height, width) + 1  # large enough to reach across the whole image
    windows = []
    window = 3
    while True:
        windows.append(window)
        if window >= max_window:
            break
        window = 2 * window + 1  # 3, 7, 15, 31, ...: each window about half the next
    sums = cv2.integral(values, sdepth=cv2.CV_64F).reshape(-1)
    counts = cv2.integral(valid.astype(np.uint8), sdepth=cv2.CV_32S).reshape(-1)
    stride = width + 1

    def box_corners(rows: np.ndarray, cols: np.ndarray, half: int):
        # window clipped at the image border; integral-image corner indices
        top = np.maximum(rows - half, 0) * stride
        bottom = np.minimum(rows + half + 1, height) * stride
        left = np.maximum(cols - half, 0)
        right = np.minimum(cols + half + 1, width)
        return bottom + right, top + right, bottom + left, top + left

    def box(table: np.ndarray, corners) -> np.ndarray:
        a, b, c, d = corners
        return table.take(a) - table.take(b) - table.take(c) + table.take(d)

    # Coarse-to-fine overwriting leaves every hole with the mean of the finest window that sees
    # valid pixels; going fine-to-coarse and stopping once every hole has a value gives the same
    # map and only visits the holes still open (wide holes need the large windows).
    holes = np.flatnonzero(~valid)  # flat indices: far cheaper than 2-D nonzero and fancy indexing
    rows, cols = np.divmod(holes, width)
    out = filled.reshape(-1)
    for window in windows:
        corners = box_corners(rows, cols, window // 2)
        count = box(counts, corners)
        reached = count > 0
        if reached.any():
            mean = box(sums, [c[reached] for c in corners]) / count[reached]
            out[holes[reached]] = mean.astype(np.float32)
            keep = ~reached
            holes, rows, cols = holes[keep], rows[keep], cols[keep]
        if holes.size == 0:
            break
    if holes.size:
        out[holes] = float(disparity[valid].mean())  # beyond the largest window
    return filled


# ------------------------------------------------------------------------------------------- geometry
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


# ------------------------------------------------------------------------------------------- pipeline
@dataclass
class StereoProducts:
    params: StereoParams
    result: DisparityResult
    points: np.ndarray
    colors: np.ndarray | None
    pixels: np.ndarray  # (N, 2) row, col of each point in the rectified left image
    rectified_left: np.ndarray
    q: np.ndarray
    timings_s: dict
    depth_range_m: tuple[float, float] = DEFAULT_DEPTH_RANGE_M


def reconstruct_pair(
    left: np.ndarray,
    right: np.ndarray,
    *,
    calibration: dict | None = None,
    focal_px: float | None = None,
    baseline_m: float | None = None,
    cx: float | None = None,
    cy: float | None = None,
    params: StereoParams | None = None,
    match_depth_range_m: tuple[float, float] | None = (0.2, 0.8),
    depth_range_m: tuple[float, float] | None = DEFAULT_DEPTH_RANGE_M,
    use_filled: bool = True,
    maps=None,
) -> StereoProducts:
    """Full stereo of one pair. With a ``calibration`` the pair is rectified first; otherwise it must be
    rectified already and ``focal_px``, ``baseline_m`` (and ``cx``, ``cy``) describe it.
    ``match_depth_range_m`` (the depths of interest) sets the disparity search; None estimates it from
    the pair. ``depth_range_m`` cuts the cloud; None keeps the depths the search covers."""
    timings = {}
    start = time.perf_counter()
    if calibration is not None:
        left, right = rectify_pair(left, right, calibration, maps)
        q = np.array(calibration["Q"], dtype=np.float64)
        focal_px = float(calibration["P1"][0][0])
        baseline_m = float(calibration["baseline_m"])
    else:
        if focal_px is None or baseline_m is None:
            raise ReconstructionError(
                "stereo: need a calibration, or focal_px and baseline_m of a rectified pair"
            )
        height, width = left.shape[:2]
        q = q_from_rectified(
            focal_px,
            (width - 1) / 2 if cx is None else cx,
            (height - 1) / 2 if cy is None else cy,
            baseline_m,
        )
    timings["rectify_s"] = time.perf_counter() - start
    if params is None:
        if match_depth_range_m is None:
            low, count = estimate_disparity_range(left, right)
            params = params_for_range(left, low, count)
        else:
            params = params_for_rig(left, focal_px, baseline_m, match_depth_range_m)
    if depth_range_m is None:
        focal_baseline = focal_px * baseline_m
        depth_range_m = (
            focal_baseline / (params.max_disparity + 1),
            focal_baseline / max(params.min_disparity, 0.5),
        )
    result = compute_disparity(left, right, params, fill=use_filled)
    timings.update(result.timings_s)
    start = time.perf_counter()
    if use_filled:
        disparity, valid = result.filled, np.ones_like(result.valid)
    else:
        disparity, valid = result.disparity, result.valid
    points, colors, pixels = disparity_to_points(disparity, valid, q, left, depth_range_m)
    timings["reproject_s"] = time.perf_counter() - start
    log.info(
        "stereo pair",
        points=len(points),
        density=round(result.density, 3),
        min_disparity=params.min_disparity,
        num_disparities=params.num_disparities,
        block_size=params.block_size,
        **{k: round(v, 3) for k, v in timings.items()},
    )
    return StereoProducts(params, result, points, colors, pixels, left, q, timings, tuple(depth_range_m))


def save_stereo_products(products: StereoProducts, out_dir: Path, stem: str) -> dict:
    """PLY cloud, disparity PNG (false colour beside the rectified left image) and a JSON summary."""
    from host.pictures import save_disparity_picture

    out_dir.mkdir(parents=True, exist_ok=True)
    ply = write_ply(out_dir / f"{stem}.ply", products.points, products.colors)
    raw_name = None
    if products.result.filled is not None:
        # the checked-only cloud beside the dense one: filled pixels are interpolated, not measured
        raw_points, raw_colors, _ = disparity_to_points(
            products.result.disparity,
            products.result.valid,
            products.q,
            products.rectified_left,
            products.depth_range_m,
        )
        raw_name = write_ply(out_dir / f"{stem}_raw.ply", raw_points, raw_colors).name
    shown = products.result.filled if products.result.filled is not None else products.result.disparity
    png = save_disparity_picture(
        out_dir / f"{stem}_disparity.png", shown, np.isfinite(shown), products.rectified_left
    )
    raw_png = save_disparity_picture(
        out_dir / f"{stem}_disparity_raw.png", products.result.disparity, products.result.valid
    )
    summary = {
        "cloud": ply.name,
        "raw_cloud": raw_name,
        "disparity_png": png.name,
        "raw_disparity_png": raw_png.name,
        "points": len(products.points),
        "raw_density": products.result.density,
        "params": {k: v for k, v in asdict(products.params).items()},
        "timings_s": products.timings_s,
    }
    (out_dir / f"{stem}_stereo.json").write_text(json.dumps(summary, indent=2))
    return summary


# ----------------------------------------------------------------------------------------- evaluation
@dataclass
class MiddleburyScene:
    name: str
    left: np.ndarray  # BGR
    right: np.ndarray
    truth: np.ndarray  # float32 disparity, 0 = unknown
    nonocc: np.ndarray  # bool evaluation mask
    num_disparities: int  # the solver's disparity count from info.txt (max disparity + 1)


def load_middlebury_scene(folder: str | Path) -> MiddleburyScene:
    """A Middlebury v2 scene as laid out in shared data (imL, imR, groundtruth x scale, nonocc)."""
    folder = Path(folder)
    lines = (folder / "info.txt").read_text().split()
    scale, count = float(lines[0]), int(lines[1])
    left, right = cv2.imread(str(folder / "imL.png")), cv2.imread(str(folder / "imR.png"))
    truth = cv2.imread(str(folder / "groundtruth.png"), cv2.IMREAD_GRAYSCALE)
    nonocc = cv2.imread(str(folder / "nonocc.png"), cv2.IMREAD_GRAYSCALE)
    if left is None or right is None or truth is None or nonocc is None:
        raise StorageError(f"{folder}: incomplete Middlebury scene")
    return MiddleburyScene(
        folder.name, left, right, truth.astype(np.float32) / scale, (nonocc == 255) & (truth > 0), count
    )


def evaluate_disparity(
    disparity: np.ndarray, valid: np.ndarray, truth: np.ndarray, mask: np.ndarray, bad_threshold: float = 1.0
) -> dict:
    """Bad-pixel rate (|error| > bad_threshold) and mean absolute error over ``mask`` where ``valid``;
    density = share of the mask that has a valid estimate."""
    evaluated = mask & valid & np.isfinite(disparity)
    error = np.abs(disparity[evaluated] - truth[evaluated])
    return {
        "bad_rate": float(np.mean(error > bad_threshold)) if error.size else float("nan"),
        "mae": float(error.mean()) if error.size else float("nan"),
        "density": float(evaluated.sum() / max(mask.sum(), 1)),
    }


def textbook_sgbm(
    left: np.ndarray, right: np.ndarray, num_disparities: int, block_size: int = 5
) -> np.ndarray:
    """A plain cv2.StereoSGBM with the parameters of OpenCV's stereo_match sample (the baseline);
    returns float disparity, NaN where SGBM marks it invalid."""
    channels = 1 if left.ndim == 2 else left.shape[2]
    matcher = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=int(np.ceil(num_disparities / 16)) * 16,
        blockSize=block_size,
        P1=8 * channels * block_size**2,
        P2=32 * channels * block_size**2,
        disp12MaxDiff=1,
        uniquenessRatio=10,
        speckleWindowSize=100,
        speckleRange=32,
    )
    disparity = matcher.compute(left, right).astype(np.float32) / 16.0
    disparity[disparity < 0] = np.nan
    return disparity


# ------------------------------------------------------------------------------------ recorded runs
def _stereo_pairs(frames: list[dict]) -> list[tuple[dict, dict]]:
    """(left, right) frame metadata sharing a trigger id (and camera, when both streams carry one)."""
    groups: dict[tuple, dict[str, dict]] = {}
    for frame in frames:
        if frame.get("stream") in ("left", "right"):
            groups.setdefault((frame.get("trigger_id"), frame.get("camera")), {})[frame["stream"]] = frame
    pairs = [(g["left"], g["right"]) for g in groups.values() if "left" in g and "right" in g]
    if not pairs:  # left and right published under two camera names
        by_trigger: dict = {}
        for frame in frames:
            if frame.get("stream") in ("left", "right"):
                by_trigger.setdefault(frame.get("trigger_id"), {})[frame["stream"]] = frame
        pairs = [(g["left"], g["right"]) for g in by_trigger.values() if "left" in g and "right" in g]
    return sorted(pairs, key=lambda p: (p[0].get("step", 0), str(p[0].get("trigger_id"))))


def _geometry_from_metadata(left_meta: dict, run_dir: Path) -> dict:
    """How to treat a pair without an explicit calibration: a calibration record carried in the
    metadata or stored beside the run, else the intrinsics plus ``stereo.baseline_m`` of a pair that
    the camera already rectified (simulated rigs, factory-rectified USB binocular cameras)."""
    from host.calibration import load_calibration

    stereo = left_meta.get("stereo") or (left_meta.get("intrinsics") or {}).get("stereo") or {}
    record = left_meta.get("calibration") or stereo.get("calibration")
    if isinstance(record, dict) and "Q" in record:
        return {"calibration": record}
    if isinstance(record, str):
        return {"calibration": load_calibration(run_dir / record)}
    if (run_dir / "calibration.json").exists():
        return {"calibration": load_calibration(run_dir / "calibration.json")}
    intrinsics = left_meta.get("intrinsics") or {}
    if "baseline_m" not in stereo or "fx" not in intrinsics:
        raise ReconstructionError(
            f"stereo: frame {left_meta.get('file')} has no calibration and no intrinsics + stereo.baseline_m"
        )
    if any(abs(float(c)) > 1e-9 for c in intrinsics.get("dist") or []) and not stereo.get("rectified", False):
        log.warning(
            "stereo pair has lens distortion but no calibration; matching it unrectified",
            file=left_meta.get("file"),
        )
    return {
        "focal_px": float(intrinsics["fx"]),
        "baseline_m": float(stereo["baseline_m"]),
        "cx": float(intrinsics.get("cx", (intrinsics.get("width", 1) - 1) / 2)),
        "cy": float(intrinsics.get("cy", (intrinsics.get("height", 1) - 1) / 2)),
    }


def match_range_for(
    left_meta: dict, override: tuple[float, float] | None = None
) -> tuple[float, float] | None:
    """The depth range of interest of a pair: the caller's, else the metadata's ``stereo.depth_range_m``,
    else None (estimated from the images)."""
    if override is not None:
        return tuple(override)
    stereo = left_meta.get("stereo") or (left_meta.get("intrinsics") or {}).get("stereo") or {}
    found = stereo.get("depth_range_m")
    return tuple(found) if found else None


def process_stereo_run(
    run_dir: Path,
    calibration: dict | None = None,
    *,
    match_depth_range_m: tuple[float, float] | None = None,
    depth_range_m: tuple[float, float] | None = None,
) -> dict:
    """Stereo products of every left/right pair of a recorded run, under ``products/``: per pair
    ``stereo_<trigger>.ply`` (coloured cloud of the filled, dense disparity), ``..._raw.ply`` (only
    the checked pixels), ``..._disparity.png`` (rectified left + filled disparity),
    ``..._disparity_raw.png``, ``..._stereo.json``; and ``stereo.json`` listing them."""
    from tqdm import tqdm

    from host.runs import load_run

    run = load_run(run_dir)
    pairs = _stereo_pairs(run.frames)
    if not pairs:
        raise ReconstructionError(f"{run_dir}: no left/right frame pairs to process")
    products_dir = run.products
    summaries = []
    maps_cache: dict = {}
    for left_meta, right_meta in tqdm(pairs, desc="stereo pairs", unit="pair"):
        # frames are stored RGB; the pipeline works in OpenCV's BGR order
        left = run.image(left_meta)
        right = run.image(right_meta)
        if left.ndim == 3:
            left, right = cv2.cvtColor(left, cv2.COLOR_RGB2BGR), cv2.cvtColor(right, cv2.COLOR_RGB2BGR)
        geometry = (
            {"calibration": calibration}
            if calibration is not None
            else _geometry_from_metadata(left_meta, run.path)
        )
        match_range = match_range_for(left_meta, match_depth_range_m)
        maps = None
        if geometry.get("calibration") is not None:
            key = id(geometry["calibration"])
            if key not in maps_cache:
                from host.calibration import rectification_maps

                maps_cache[key] = rectification_maps(geometry["calibration"])
            maps = maps_cache[key]
        products = reconstruct_pair(
            left,
            right,
            **geometry,
            match_depth_range_m=match_range,
            depth_range_m=depth_range_m or match_range,
            maps=maps,
        )
        stem = f"stereo_{file_safe(left_meta.get('trigger_id', len(summaries)))}"
        summary = save_stereo_products(products, products_dir, stem)
        summary.update(
            left=left_meta.get("file"),
            right=right_meta.get("file"),
            trigger_id=left_meta.get("trigger_id"),
            step=left_meta.get("step"),
        )
        summaries.append(summary)
    index = {"pairs": summaries, "count": len(summaries)}
    (products_dir / "stereo.json").write_text(json.dumps(index, indent=2, default=str))
    log.info("stereo run processed", run=str(run_dir), pairs=len(summaries))
    return index


def main_stereo(argv: list[str]) -> int:
    """``python -m host stereo``: a recorded run (RUN_DIR) or one pair (--left/--right)."""
    from host.cli_types import finite_float

    parser = argparse.ArgumentParser(prog="python -m host stereo", description=__doc__.split("\n")[0])
    parser.add_argument("run_dir", nargs="?", help="recorded run folder")
    parser.add_argument("--left", help="left image (single-pair mode)")
    parser.add_argument("--right", help="right image (single-pair mode)")
    parser.add_argument("--calibration", help="stereo calibration JSON from 'python -m host calibrate'")
    parser.add_argument(
        "--focal-px",
        type=finite_float(0.0, 1e6, low_open=True),
        help="focal length of an already rectified pair",
    )
    parser.add_argument(
        "--baseline-m",
        type=finite_float(0.0, 100.0, low_open=True),
        help="baseline of an already rectified pair",
    )
    parser.add_argument(
        "--match-depth",
        type=finite_float(0.0, 1e4, low_open=True),
        nargs=2,
        metavar=("NEAR", "FAR"),
        help="depth range of interest in metres (sets the disparity search)",
    )
    parser.add_argument(
        "--depth-cut",
        type=finite_float(0.0, 1e4, low_open=True),
        nargs=2,
        metavar=("NEAR", "FAR"),
        help="keep points in this depth range (m); default: the matched range",
    )
    parser.add_argument("--out", help="output folder in single-pair mode")
    args = parser.parse_args(argv)
    calibration = None
    if args.calibration:
        from host.calibration import load_calibration

        calibration = load_calibration(args.calibration)
    if args.run_dir:
        index = process_stereo_run(
            Path(args.run_dir),
            calibration,
            match_depth_range_m=tuple(args.match_depth) if args.match_depth else None,
            depth_range_m=tuple(args.depth_cut) if args.depth_cut else None,
        )
        print(f"{index['count']} stereo pairs -> {Path(args.run_dir) / 'products'}")
        return 0
    if not (args.left and args.right and args.out):
        parser.error("give RUN_DIR, or --left, --right and --out")
    left, right = cv2.imread(args.left), cv2.imread(args.right)
    if left is None or right is None:
        raise StorageError(f"cannot read {args.left if left is None else args.right}")
    if left.shape != right.shape:  # before any matching: say it plainly
        raise StorageError(
            f"left {args.left} is {left.shape[1]}x{left.shape[0]}, right {args.right} is "
            f"{right.shape[1]}x{right.shape[0]}: a stereo pair has one size"
        )
    if calibration is not None and list(calibration["image_size"]) != [left.shape[1], left.shape[0]]:
        raise StorageError(
            f"the pair is {left.shape[1]}x{left.shape[0]}, the calibration {args.calibration} is for "
            f"{calibration['image_size'][0]}x{calibration['image_size'][1]}"
        )
    if calibration is None and (args.focal_px is None or args.baseline_m is None):
        parser.error("give --calibration, or --focal-px and --baseline-m of an already rectified pair")
    geometry = (
        {"calibration": calibration}
        if calibration is not None
        else {"focal_px": args.focal_px, "baseline_m": args.baseline_m}
    )
    products = reconstruct_pair(
        left,
        right,
        **geometry,
        match_depth_range_m=tuple(args.match_depth) if args.match_depth else None,
        depth_range_m=tuple(args.depth_cut) if args.depth_cut else None,
    )
    summary = save_stereo_products(products, Path(args.out), Path(args.left).stem)
    print(f"{summary['points']} points, raw density {summary['raw_density']:.3f} -> {args.out}")
    return 0
