"""Disparity of a rectified pair: SGBM both ways, left-right check, speckle and median filters, hole filling."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
import structlog

from agent.errors import ReconstructionError
from host.stereo.params import StereoParams, _grey, _sgbm_padded

log = structlog.get_logger()


@dataclass
class DisparityResult:
    disparity: np.ndarray  # float32 px, raw (filtered, not filled); NaN where invalid
    valid: np.ndarray  # bool
    filled: np.ndarray | None = None  # float32 px, 100 % dense
    timings_s: dict = field(default_factory=dict)

    @property
    def density(self) -> float:
        return float(self.valid.mean())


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
