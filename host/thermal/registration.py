"""Thermal -> colour registration (module doc of ``host.thermal``, step 1)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import cv2
import numpy as np

from agent.errors import ReconstructionError
from host.stage import stage
from host.thermal.config import ThermalConfig
from host.thermal.geometry import DenseGrid, FusionGeometry
from host.thermal.images import _normalise, canopy_mask, sharpen_laplacian, ssim_masked


@dataclass
class Registration:
    homography: np.ndarray  # thermal pixel -> rectified-left pixel, with the refined offset applied
    offset_px: tuple[float, float]  # refinement of the calibrated projection, thermal pixels (x, y)
    ssim: float
    ssim_unrefined: float
    matches: int
    triangulated: int
    inliers: int
    transfer_rms_px: float  # homography transfer error on the RANSAC inliers (left-image pixels)
    control_point_error_px: float | None = None
    flags: list[str] = field(default_factory=list)
    timings_s: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["homography"] = np.asarray(self.homography).tolist()
        return out


def _features(gray: np.ndarray, mask: np.ndarray, config: ThermalConfig):
    if config.detector == "sift":
        detector = cv2.SIFT_create(nfeatures=config.max_features)
        norm = cv2.NORM_L2
    elif config.detector == "orb":
        detector = cv2.ORB_create(nfeatures=config.max_features)
        norm = cv2.NORM_HAMMING
    else:
        raise ValueError(f"unknown detector {config.detector!r}: use 'sift' or 'orb'")
    dilated = cv2.dilate(mask.astype(np.uint8) * 255, np.ones((7, 7), np.uint8))
    keypoints, descriptors = detector.detectAndCompute(gray, dilated)
    return keypoints, descriptors, norm


def match_left_right(
    left_rect: np.ndarray, right_rect: np.ndarray, config: ThermalConfig, disparity_range: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """Canopy feature matches of a rectified pair: (N, 2) left and right (x, y) pixels."""
    # features on a reduced copy of large images: area averaging removes pixel-level texture noise
    # that matches nowhere, and SIFT's own scale space handles the rest
    scale = min(1.0, config.feature_max_width / left_rect.shape[1])
    points = []
    for image in (left_rect, right_rect):
        if scale < 1.0:
            image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        gray = sharpen_laplacian(
            cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), config.sharpen, config.presmooth_sigma
        )
        points.append(_features(gray, canopy_mask(image, config), config))
    (kp_l, des_l, norm), (kp_r, des_r, _) = points
    for keypoints in (kp_l, kp_r):
        for kp in keypoints:
            kp.pt = (kp.pt[0] / scale + (0.5 / scale - 0.5), kp.pt[1] / scale + (0.5 / scale - 0.5))
    if des_l is None or des_r is None or len(kp_l) < 2 or len(kp_r) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    matcher = cv2.BFMatcher(norm)
    pairs = matcher.knnMatch(des_l, des_r, k=2)
    left, right = [], []
    d_lo, d_hi = disparity_range
    for pair in pairs:
        if len(pair) < 2:
            continue
        best, second = pair
        if best.distance >= config.ratio * second.distance:
            continue
        pl, pr = kp_l[best.queryIdx].pt, kp_r[best.trainIdx].pt
        disparity = pl[0] - pr[0]
        # epipolar constraint of a rectified pair: same row, disparity within the rig's depth range
        if abs(pl[1] - pr[1]) <= config.epipolar_tol_px and d_lo <= disparity <= d_hi:
            left.append(pl)
            right.append(pr)
    return np.array(left, float).reshape(-1, 2), np.array(right, float).reshape(-1, 2)


def _translation(dx: float, dy: float) -> np.ndarray:
    return np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]])


def register_capture(
    left_rect: np.ndarray,
    right_rect: np.ndarray,
    thermal: np.ndarray,
    geometry: FusionGeometry,
    config: ThermalConfig,
    control_points: tuple[np.ndarray, np.ndarray] | None = None,
    dense: DenseGrid | None = None,
) -> Registration:
    """Register the thermal image to the rectified left image (see the module doc, step 1)."""
    timings: dict[str, float] = {}
    fb = geometry.focal_px * geometry.baseline_m
    z_lo, z_hi = config.depth_range_m
    with stage("features", timings, key="features_s"):
        left_px, right_px = match_left_right(left_rect, right_rect, config, (fb / z_hi, fb / z_lo))
    if len(left_px) < config.min_matches:
        raise ReconstructionError(
            f"thermal registration: only {len(left_px)} canopy feature matches between "
            f"left and right (need {config.min_matches}); too little texture or "
            "canopy in view, or the HSV thresholds miss the canopy"
        )
    with stage("homography", timings, key="homography_s"):
        H, counts, transfer_rms = _calibrated_homography(left_px, right_px, geometry, config)
    if dense is None:
        raise ReconstructionError("thermal registration: the SSIM refinement needs the dense stereo grid")
    with stage("ssim_refine", timings, key="ssim_refine_s"):
        score = _offset_scorer(thermal, dense)
        unrefined = score(0.0, 0.0)
        ssim_best, dx, dy = _search_offset(score, unrefined, config)
    H_refined = H @ _translation(-dx, -dy)
    flags = []
    span = config.offset_search_px
    if max(abs(dx), abs(dy)) >= span - 1e-9:
        flags.append(
            f"SSIM offset hit the search limit ({dx:+.2f}, {dy:+.2f}) px: the calibration may be off"
        )
    if ssim_best < config.ssim_min:
        flags.append(f"low thermal-colour SSIM {ssim_best:.3f} (< {config.ssim_min}): registration doubtful")
    cp_error = None
    if control_points is not None and len(control_points[0]):
        left_cp, thermal_cp = (np.asarray(c, float).reshape(-1, 2) for c in control_points)
        mapped_cp = cv2.perspectiveTransform(thermal_cp.reshape(-1, 1, 2), H_refined).reshape(-1, 2)
        cp_error = float(np.mean(np.linalg.norm(mapped_cp - left_cp, axis=1)))
    return Registration(
        homography=H_refined,
        offset_px=(dx, dy),
        ssim=ssim_best,
        ssim_unrefined=unrefined,
        **counts,
        transfer_rms_px=transfer_rms,
        control_point_error_px=cp_error,
        flags=flags,
        timings_s=timings,
    )


def _calibrated_homography(
    left_px: np.ndarray, right_px: np.ndarray, geometry: FusionGeometry, config: ThermalConfig
) -> tuple[np.ndarray, dict[str, int], float]:
    """Matches triangulated, projected into the thermal image, and a RANSAC homography thermal -> left.
    Returns (H, {matches, triangulated, inliers}, transfer RMS on the inliers in left pixels)."""
    z_lo, z_hi = config.depth_range_m
    homog = cv2.triangulatePoints(geometry.P1, geometry.P2, left_px.T, right_px.T)
    points = (homog[:3] / homog[3]).T
    in_front = (points[:, 2] > z_lo) & (points[:, 2] < z_hi) & (geometry.depth_in_thermal(points) > 0)
    points, left_px = points[in_front], left_px[in_front]
    thermal_px = geometry.project_to_thermal(points)
    tw, th = geometry.thermal_size
    seen = (
        (thermal_px[:, 0] >= 0)
        & (thermal_px[:, 0] <= tw - 1)
        & (thermal_px[:, 1] >= 0)
        & (thermal_px[:, 1] <= th - 1)
    )
    thermal_px, left_px = thermal_px[seen], left_px[seen]
    if len(thermal_px) < config.min_matches:
        raise ReconstructionError(
            f"thermal registration: only {len(thermal_px)} triangulated canopy points "
            f"project into the thermal image (need {config.min_matches})"
        )
    cv2.setRNGSeed(0)  # RANSAC: the same capture gives the same homography
    H, inlier_mask = cv2.findHomography(thermal_px, left_px, cv2.RANSAC, config.ransac_px)
    if H is None:
        raise ReconstructionError("thermal registration: RANSAC found no homography")
    inliers = inlier_mask.ravel().astype(bool)
    if inliers.sum() < config.min_matches:
        raise ReconstructionError(
            f"thermal registration: {int(inliers.sum())} homography inliers (need {config.min_matches})"
        )
    mapped = cv2.perspectiveTransform(thermal_px[inliers].reshape(-1, 1, 2), H).reshape(-1, 2)
    transfer_rms = float(np.sqrt(np.mean(np.sum((mapped - left_px[inliers]) ** 2, axis=1))))
    counts = {
        "matches": int(len(in_front)),
        "triangulated": int(in_front.sum()),
        "inliers": int(inliers.sum()),
    }
    return H, counts, transfer_rms


def _offset_scorer(thermal: np.ndarray, dense: DenseGrid) -> Callable[[float, float], float]:
    """SSIM, as a function of a thermal-pixel offset, between the colour image's canopy greenness and
    the thermal image (cool = bright) sampled where each left pixel's surface projects (dense stereo
    depth): unlike a warp by one homography this has no parallax between leaves at different heights,
    so the optimum is the true offset."""
    map_x, map_y, green, region_base = dense.map_x, dense.map_y, dense.green, dense.region
    ys, xs = np.nonzero(region_base)
    if len(ys):  # only the canopy's bounding box matters: crop once, every candidate offset is cheaper
        pad = 8
        y0, y1 = max(int(ys.min()) - pad, 0), int(ys.max()) + pad + 1
        x0, x1 = max(int(xs.min()) - pad, 0), int(xs.max()) + pad + 1
        map_x, map_y = map_x[y0:y1, x0:x1], map_y[y0:y1, x0:x1]
        green, region_base = green[y0:y1, x0:x1], region_base[y0:y1, x0:x1]
    thermal_f = thermal.astype(np.float32)

    def score(dx: float, dy: float) -> float:
        sampled = cv2.remap(
            thermal_f,
            map_x + np.float32(dx),
            map_y + np.float32(dy),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=float("nan"),
        )
        region = region_base & np.isfinite(sampled)
        if region.sum() < 200:
            return -1.0
        a = _normalise(green, region)
        b = _normalise(-np.nan_to_num(sampled, nan=float(np.nanmean(sampled))), region)
        return ssim_masked(a, b, region)

    return score


def _search_offset(
    score: Callable[[float, float], float], unrefined: float, config: ThermalConfig
) -> tuple[float, float, float]:
    """(best SSIM, dx, dy): a coarse grid over the search, a fine grid around its best, then a parabola
    through the best fine sample and its neighbours per axis (sub-step)."""
    best = (unrefined, 0.0, 0.0)
    span = config.offset_search_px
    coarse = np.arange(-span, span + 1e-9, config.offset_coarse_step_px)
    for dy in coarse:
        for dx in coarse:
            s = score(float(dx), float(dy))
            if s > best[0]:
                best = (s, float(dx), float(dy))
    fine = np.arange(
        -config.offset_coarse_step_px, config.offset_coarse_step_px + 1e-9, config.offset_fine_step_px
    )
    centre = best[1:]
    grid: dict[tuple[float, float], float] = {}
    for dy in fine:
        for dx in fine:
            cx, cy = centre[0] + float(dx), centre[1] + float(dy)
            if abs(cx) > span or abs(cy) > span:
                continue
            s = score(cx, cy)
            grid[(round(cx, 6), round(cy, 6))] = s
            if s > best[0]:
                best = (s, cx, cy)
    step = config.offset_fine_step_px
    bx, by = best[1], best[2]
    sub = [bx, by]
    for axis in (0, 1):
        minus = grid.get((round(bx - step * (axis == 0), 6), round(by - step * (axis == 1), 6)))
        plus = grid.get((round(bx + step * (axis == 0), 6), round(by + step * (axis == 1), 6)))
        if minus is not None and plus is not None:
            curvature = minus - 2 * best[0] + plus
            if curvature < 0:
                sub[axis] += float(np.clip(0.5 * (minus - plus) / curvature, -0.5, 0.5)) * step
    sub_score = score(sub[0], sub[1])
    if sub_score >= best[0]:
        best = (sub_score, sub[0], sub[1])
    return best
