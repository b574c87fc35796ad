"""Stereo parameters from the rig and the image: disparity range, block size, SGBM settings."""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
import structlog

from agent.errors import ReconstructionError

log = structlog.get_logger()

DEFAULT_DEPTH_RANGE_M = (0.002, 0.8)  # the field rig's cut
SHIFT_MARGIN_PX = (
    16  # real columns kept before the shifted match: identical accuracy (Middlebury cones, minD 10-20)
)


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


def _grey(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def _sgbm_padded(params: StereoParams, left: np.ndarray, right: np.ndarray, pad: bool = True) -> np.ndarray:
    """Fixed-point (x16) left disparity, invalid = (minDisparity - 1) * 16. SGBM gives up on the first
    minDisparity + numDisparities columns even where their match lies inside the right image (up to a
    fifth of a wide field image), so both views are padded on the left and the padding cut off again
    (``pad=False`` leaves that strip invalid, for a caller that matches it otherwise).
    With minDisparity > 0 the pair is first shifted by it (left loses its first minDisparity columns,
    which no disparity of the range can match, right its last ones) and matched from 0: the padding
    is numDisparities instead of minDisparity + numDisparities, and SGBM's width shrinks by
    2 x minDisparity columns (a rig at 0.2-0.8 m has minDisparity ~ numDisparities / 3)."""
    height, width = left.shape[:2]
    shift = max(params.min_disparity - SHIFT_MARGIN_PX, 0)
    if shift >= width:
        return np.full((height, width), (params.min_disparity - 1) * 16, np.int16)
    matched = replace(params, min_disparity=params.min_disparity - shift)
    if shift:
        left, right = left[:, shift:], right[:, : width - shift]
    pad = max(matched.min_disparity + matched.num_disparities, 0) if pad else 0
    if pad:
        left = cv2.copyMakeBorder(left, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
        right = cv2.copyMakeBorder(right, 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    fixed = matched.matcher().compute(left, right)[:, pad:]
    if not shift:
        return fixed
    out = np.full((height, width), (params.min_disparity - 1) * 16, np.int16)
    found = fixed > (matched.min_disparity - 1) * 16
    np.add(fixed, np.int16(shift * 16), out=out[:, shift:], where=found)
    return out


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
