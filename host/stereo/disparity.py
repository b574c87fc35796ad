"""Disparity of a rectified pair: SGBM both ways, left-right check, speckle and median filters, hole filling."""

from __future__ import annotations

import functools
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
    """(fixed-point left disparity, float right disparity at its own resolution (NaN = none), that
    resolution's scale: 1 or 2). The right view is matched as the mirrored problem (same positive
    disparities). ``half_right`` matches it at half resolution, 8x cheaper, which is enough to confirm
    or reject the full-resolution left result; its map stays at half size (the check samples it
    there). Two full-size runs go in parallel threads (OpenCV releases the GIL)."""
    if half_right:
        return (*_match_with_half_views(left, right, params), 2)
    invalid_fixed = (params.min_disparity - 1) * 16

    def right_to_left():
        fixed = cv2.flip(_sgbm_padded(params, cv2.flip(right, 1), cv2.flip(left, 1)), 1)
        return np.where(fixed > invalid_fixed, fixed.astype(np.float32) / 16.0, np.nan)

    with ThreadPoolExecutor(max_workers=1) as pool:
        future_right = pool.submit(right_to_left)
        fixed_left = _sgbm_padded(params, left, right)
        disparity_right = future_right.result()
    return fixed_left, disparity_right, 1


STRIP_MARGIN_PX = 32  # half-size columns matched beyond the left strip, so its aggregation has context


def _match_with_half_views(left: np.ndarray, right: np.ndarray, params: StereoParams):
    """The large-image path: the left view at full resolution *without* padding, the right view and
    the left strip SGBM leaves unmatched (its first minDisparity + numDisparities columns) from the
    half-size pair, which costs 1/8 of a full match per view. Padding the full-size pair instead cost
    numDisparities / width more SGBM work (14 % at 1280x720 with 176 disparities); the strip at half
    size costs ~2 %. (SGBM_3WAY already uses every core, so the passes simply follow each other.)"""
    height, width = left.shape[:2]
    small_left = cv2.resize(left, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    small_right = cv2.resize(right, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    low = int(np.floor(params.min_disparity / 2))
    count = int(np.ceil((params.max_disparity / 2 - low + 1) / 16.0)) * 16
    half = replace(params, min_disparity=low, num_disparities=count)
    fixed_right = cv2.flip(_sgbm_padded(half, cv2.flip(small_right, 1), cv2.flip(small_left, 1)), 1)
    disparity_right = np.where(fixed_right > (low - 1) * 16, fixed_right.astype(np.float32) / 8.0, np.nan)

    fixed_left = _sgbm_padded(params, left, right, pad=False)
    edge = min(max(params.max_disparity + 1, 0), width)  # columns left unmatched without padding
    if edge:
        columns = min(small_left.shape[1], -(-edge // 2) + STRIP_MARGIN_PX)
        strip = _sgbm_padded(half, small_left[:, :columns], small_right[:, :columns])
        found = (strip > (low - 1) * 16).astype(np.float32)
        values = strip.astype(np.float32) * found
        size = (2 * columns, 2 * strip.shape[0])
        # bilinear mean of the valid half-size estimates around each full-size pixel
        weight = cv2.resize(found, size, interpolation=cv2.INTER_LINEAR)[:height, :edge]
        total = cv2.resize(values, size, interpolation=cv2.INTER_LINEAR)[:height, :edge]
        ok = weight > 0.99
        upsampled = np.rint(2 * total / np.maximum(weight, 1e-6)).astype(np.int16)
        region = fixed_left[: upsampled.shape[0], :edge]
        np.copyto(region, upsampled, where=ok & (region <= (params.min_disparity - 1) * 16))
    return fixed_left, disparity_right


def left_right_check(
    disparity_left: np.ndarray,
    disparity_right: np.ndarray,
    valid_left: np.ndarray,
    valid_right: np.ndarray,
    max_diff: float,
    scale: int = 1,
) -> np.ndarray:
    """Valid mask of left disparities confirmed by the right view: d_R(x - d_L(x)) ~ d_L(x).

    The right map (full size, or 1/``scale`` of it: pixel (x, y) of the left view then reads
    (floor(x / scale), floor(y / scale)), as a nearest-neighbour upscale would) is sampled at x - d_L
    by one nearest-neighbour ``cv2.remap`` (NaN outside the image and where the right view has no
    estimate), not by fancy indexing: 5-10x faster at 1280x720."""
    height, width = disparity_left.shape
    # in place on one float map: each fresh full-size array costs its page faults as well
    map_x = np.where(valid_left, disparity_left, np.float32(0)).astype(np.float32, copy=False)
    np.subtract(np.arange(width, dtype=np.float32)[None, :], map_x, out=map_x)
    np.rint(map_x, out=map_x)
    if scale > 1:
        np.multiply(map_x, np.float32(1.0 / scale), out=map_x)  # exact: scale is a power of 2
        np.floor(map_x, out=map_x)
    right = np.where(valid_right, disparity_right, np.float32(np.nan)).astype(np.float32, copy=False)
    seen = cv2.remap(
        right,
        map_x,
        _row_map(height, width, scale),
        cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=float("nan"),
    )
    np.subtract(seen, disparity_left, out=seen)
    np.abs(seen, out=seen)
    with np.errstate(invalid="ignore"):
        confirmed = np.less_equal(seen, np.float32(max_diff))
    confirmed &= valid_left
    return confirmed


@functools.lru_cache(maxsize=4)
def _row_map(height: int, width: int, scale: int) -> np.ndarray:
    """The y map of the check, floor(y / scale) at every pixel: the same for every pair of a size."""
    rows = np.floor(np.arange(height, dtype=np.float32) / scale)
    map_y = np.empty((height, width), np.float32)
    map_y[...] = rows[:, None]
    map_y.flags.writeable = False
    return map_y


def _filtered(fixed_left: np.ndarray, valid: np.ndarray, params: StereoParams, pixels: int):
    """(disparity float32 with NaN where invalid, valid): speckle islands removed, then the 5x5
    median taken wherever the window's median is itself a valid disparity. Fused on the fixed-point
    map: it is speckle-filtered in place, its median is taken on the uint16 offsets from the invalid
    value (the same order as the float disparities, so the very same medians, at a third of the
    float median's cost) and it is scaled to pixels once."""
    invalid_fixed = (params.min_disparity - 1) * 16
    # speckles: islands of similar disparity smaller than ~1/4000 of the image
    speckle_size = params.speckle_size or max(50, pixels // 4000)
    checked = np.where(valid, fixed_left, np.int16(invalid_fixed))  # one pass, int16
    cv2.filterSpeckles(checked, invalid_fixed, speckle_size, int(params.speckle_range * 16))
    valid = checked > invalid_fixed
    # offsets from the invalid value, 0 = invalid: modulo 2**16, exact since every value lies in
    # [invalid_fixed, 32767]
    offsets = checked.view(np.uint16)
    np.subtract(offsets, np.uint16(invalid_fixed % 65536), out=offsets)
    if params.median_size:
        median = cv2.medianBlur(offsets, params.median_size)
        np.copyto(offsets, median, where=median >= 16)  # a valid disparity: >= min_disparity
    disparity = np.multiply(offsets, np.float32(1.0 / 16.0), dtype=np.float32)
    np.add(disparity, np.float32(params.min_disparity - 1), out=disparity)  # exact: 1/16 steps
    disparity[~valid] = np.nan
    return disparity, valid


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
    fixed_left, disparity_right, scale = _match_both_ways(left_grey, right_grey, params, half_right)
    timings["sgbm_s"] = time.perf_counter() - start

    start = time.perf_counter()
    valid_left = fixed_left > (params.min_disparity - 1) * 16
    tolerance = max(params.lr_max_diff, 2.0) if half_right else params.lr_max_diff
    valid = left_right_check(
        np.multiply(fixed_left, np.float32(1.0 / 16.0), dtype=np.float32),  # one pass, exact
        disparity_right,
        valid_left,
        np.isfinite(disparity_right),
        tolerance,
        scale,
    )
    disparity, valid = _filtered(fixed_left, valid, params, left_grey.size)
    timings["filter_s"] = time.perf_counter() - start

    filled = None
    if fill:
        start = time.perf_counter()
        filled = fill_disparity_holes(disparity, valid, params.fill_max_window)
        timings["fill_s"] = time.perf_counter() - start
    return DisparityResult(disparity, valid, filled, timings)


def _hole_windows(height: int, width: int, max_window: int) -> list[int]:
    if max_window <= 0:
        max_window = 2 * max(height, width) + 1  # large enough to reach across the whole image
    windows = [3]
    while windows[-1] < max_window:
        windows.append(2 * windows[-1] + 1)  # 3, 7, 15, 31, ...: each window about half the next
    return windows


def fill_disparity_holes(disparity: np.ndarray, valid: np.ndarray, max_window: int = 0) -> np.ndarray:
    """Dense disparity by the multi-level mean filter: windows from large (``max_window``, default one
    that spans the image) halved down to 3x3; each invalid pixel gets the mean of the valid pixels in
    its window (clipped at the border), a finer window overriding a coarser one wherever it sees
    valid pixels.

    Coarse-to-fine overwriting leaves every hole with the mean of the finest window that sees valid
    pixels, and which window that is needs no trial: a window of half-size h centred on a hole sees a
    valid pixel exactly when the hole's chessboard distance to the nearest valid pixel is at most h,
    and one exact distance transform (DIST_C) gives that distance for every hole. Each hole then reads
    its window's sum and count once, from float64 and int32 integral images (exact for 1/16 px
    disparities): 0.7x the CPU of whole-image box filters level by level (1280x720, 16 % holes)."""
    height, width = valid.shape
    filled = np.where(valid, disparity, np.float32(np.nan)).astype(np.float32, copy=False)
    if valid.all():
        return filled
    if not valid.any():
        raise ReconstructionError("stereo: no valid disparity to fill holes from")
    invalid = ~valid
    holes = np.flatnonzero(invalid)  # flat indices: far cheaper than 2-D nonzero and fancy indexing
    reach = cv2.distanceTransform(invalid.view(np.uint8), cv2.DIST_C, 3).reshape(-1).take(holes)
    halves = np.array([w // 2 for w in _hole_windows(height, width, max_window)], np.int32)
    level = np.searchsorted(halves, reach)  # the finest window whose half-size reaches a valid pixel
    out = filled.reshape(-1)
    beyond = level >= halves.size
    if beyond.any():  # no window up to max_window sees a valid pixel: the mean of them all
        out[holes[beyond]] = float(disparity[valid].mean())
        holes, level = holes[~beyond], level[~beyond]
    values = np.where(valid, disparity, np.float32(0)).astype(np.float32, copy=False)
    out[holes] = _window_means(values, valid, holes, halves.take(level))
    return filled


def _window_means(values: np.ndarray, valid: np.ndarray, holes: np.ndarray, half: np.ndarray) -> np.ndarray:
    """float32 mean of the valid ``values`` in the (2 half + 1)-window centred on each hole (flat
    index), the window clipped at the image border: four corners of two integral images."""
    height, width = valid.shape
    sums = cv2.integral(values, sdepth=cv2.CV_64F).reshape(-1)  # float32 in, float64 sums: exact
    counts = cv2.integral(valid.view(np.uint8), sdepth=cv2.CV_32S).reshape(-1)
    stride = np.int32(width + 1)
    rows, cols = np.divmod(holes.astype(np.int32), np.int32(width))  # int32: half the traffic
    top = np.maximum(rows - half, 0) * stride
    bottom = np.minimum(rows + half + 1, height) * stride
    left = np.maximum(cols - half, 0)
    right = np.minimum(cols + half + 1, width)
    corners = (bottom + right, top + right, bottom + left, top + left)

    def box(table: np.ndarray) -> np.ndarray:
        a, b, c, d = corners
        return table.take(a) - table.take(b) - table.take(c) + table.take(d)

    return (box(sums) / box(counts)).astype(np.float32)
