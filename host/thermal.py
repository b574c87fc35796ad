"""Thermal-colour fusion and the crop water stress index in 3D (issue 9), as plain functions.

Per capture (a left/right colour pair and a thermal image of one trigger):

1. **Registration** (the gantry rig's method): canopy by HSV on the colour images, Laplacian sharpening,
   SIFT (or ORB) features matched left-right with Lowe's ratio test and the epipolar constraint
   (rectified pair: same row, disparity within the depth range), triangulated with the stereo
   calibration, projected into the thermal image with the thermal calibration, a RANSAC homography
   thermal -> left, then the refinement: small position offsets of the projected points are searched
   and the one (and its homography) that maximises SSIM between the thermal image and the colour image
   (canopy greenness) over the canopy region is kept. The offset is the per-capture correction of the
   calibrated geometry (mount drift), in thermal pixels. For the SSIM the thermal image is sampled
   where each left pixel's surface projects (dense stereo depth), skipping surfaces the thermal camera
   cannot see (depth buffer): a single homography would mix the parallax of leaves at different
   heights into the offset, and occluded soil beside leaves would bias it along the baseline.
2. **Temperature cloud**: the stereo cloud (``host.stereo``) restricted to the canopy; each point is
   projected into the thermal image through the calibrated geometry plus the refined offset (unlike a
   single homography this has no parallax error between leaves at different heights) and the
   temperature is sampled there; statistical outlier removal; a 2-cluster k-means on temperature per
   plant (connected canopy region) drops soil-mismatched points when the clusters are really apart.
3. **CWSI** per point (T_c - T_wet) / (T_dry - T_wet), T_dry = air + 7 degC (configurable), T_wet from
   the wet reference (a configured thermal region, or detected as the coldest uniform non-canopy patch
   below air temperature); clipped to [0, 1] with the counts; canopy mean weighted by each point's
   footprint (depth^2: an area mean, not a pixel mean that favours the leaves nearest the camera).
4. **Self-checks** (``capture_quality``): registration SSIM and offset inside its search, homography
   residual, canopy fraction of the image and the share of it the thermal camera saw, wet-reference
   spread and the dry-wet span; ``summary["trustworthy"]`` is false, with ``reasons``, when one fails.

A capture that cannot give a trustworthy figure raises ``ReconstructionError`` (frames of different
triggers, too few features, no wet reference in view); softer doubts go into ``flags``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import structlog

from agent.errors import ReconstructionError

log = structlog.get_logger()


# ------------------------------------------------------------------------------------------ config


@dataclass
class ThermalConfig:
    # canopy in HSV, OpenCV units (H 0-179, S and V 0-255) as the gantry rig gave them: H 35-100,
    # S lowered for shade and raised for direct sun
    hue: tuple[int, int] = (35, 100)
    sat_min: int = 60
    val_min: int = 25
    presmooth_sigma: float = 1.0  # Gaussian before sharpening: keeps sub-pixel texture noise out of SIFT
    sharpen: float = 0.5  # Laplacian sharpening strength
    detector: str = "sift"  # "sift" | "orb"
    feature_max_width: int = 640
    max_features: int = 6000
    ratio: float = 0.8
    epipolar_tol_px: float = 1.5
    ransac_px: float = 3.0  # in left-image pixels
    min_matches: int = 20
    offset_search_px: float = 4.0  # half-width of the SSIM offset search, thermal pixels
    offset_coarse_step_px: float = 1.0
    offset_fine_step_px: float = 0.25
    ssim_min: float = 0.15
    depth_range_m: tuple[float, float] = (0.3, 3.0)
    occlusion_tolerance_m: float = (
        0.02  # a point farther than the thermal view's nearest surface + this is hidden
    )
    outlier_neighbours: int = 50
    outlier_std_ratio: float = 0.5
    kmeans: bool = True
    kmeans_scope: str = "plant"  # "plant" | "canopy"
    kmeans_min_separation_c: float = 2.0
    kmeans_max_removed: float = 0.35  # flag when k-means drops more than this share
    min_plant_pixels: int = 200
    dry_offset_c: float = 7.0
    wet_region_thermal_px: tuple[int, int, int, int] | None = None  # x0, y0, x1, y1
    wet_window_px: int = 21
    wet_max_std_c: float = 0.35
    wet_min_depression_c: float = 1.0  # a wet surface evaporates: colder than the air by at least this
    max_trigger_skew_ms: float = 100.0
    cwsi_clip_warn: float = 0.25  # flag when more than this share of points is clipped
    # self-checks of a CWSI (``capture_quality``); a failed one makes the capture untrustworthy
    min_canopy_fraction: float = 0.01  # canopy share of the left image
    max_canopy_fraction: float = 0.9  # more: the colour rule took the background for canopy
    min_canopy_seen: float = 0.5  # share of canopy stereo points that got a temperature
    # share of canopy pixels the stereo matched, overall and for the worst plant: the mean over the
    # points is the canopy's only if the points cover it
    min_canopy_coverage: float = 0.7
    min_plant_coverage: float = 0.55
    min_reference_span_c: float = 3.0  # T_dry - T_wet: a 0.1 degC error is 0.033 CWSI at 3 degC
    max_below_wet_share: float = 0.1  # canopy points colder than the wet reference
    ground_tolerance_m: float = 0.015  # stereo points this close to the floor plane are floor
    min_ground_share: float = 0.2
    min_registration_ssim: float = 0.3

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> ThermalConfig:
        data = dict(data or {})
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown thermal options {sorted(unknown)}")
        for key in ("hue", "depth_range_m", "wet_region_thermal_px"):
            if data.get(key) is not None:
                data[key] = tuple(data[key])
        return cls(**data)


# ------------------------------------------------------------------------------------------ geometry


@dataclass
class FusionGeometry:
    """Everything geometric the fusion needs, in the rectified left camera frame.

    ``P1``/``P2``: rectified 3x4 projections; ``thermal_K``/``thermal_dist``; ``R``/``T``: rectified-left
    frame -> thermal frame; ``maps``: rectification maps (None for an already rectified pair).
    """

    image_size: tuple[int, int]
    P1: np.ndarray
    P2: np.ndarray
    baseline_m: float
    thermal_size: tuple[int, int]
    thermal_K: np.ndarray
    thermal_dist: np.ndarray
    R: np.ndarray
    T: np.ndarray
    stereo_calibration: dict | None = None

    @property
    def focal_px(self) -> float:
        return float(self.P1[0, 0])

    @classmethod
    def from_calibrations(cls, stereo: dict, thermal: dict) -> FusionGeometry:
        """From a ``host.calibration`` stereo record (or a rectified description: ``rectified: true``,
        ``image_size``, ``fx``, ``cx``, ``cy``, ``baseline_m``) and a thermal record
        (``K``, ``dist``, ``image_size``, ``R``/``T`` = left camera frame -> thermal frame)."""
        size = tuple(int(v) for v in stereo["image_size"])
        if stereo.get("rectified"):
            fx, cx, cy = float(stereo["fx"]), float(stereo["cx"]), float(stereo["cy"])
            fy = float(stereo.get("fy", fx))
            baseline = float(stereo["baseline_m"])
            p1 = np.array([[fx, 0, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0]], float)
            p2 = p1.copy()
            p2[0, 3] = -fx * baseline
            rect_from_left = np.eye(3)
            calibration = None
        else:
            p1, p2 = np.array(stereo["P1"], float), np.array(stereo["P2"], float)
            baseline = float(stereo["baseline_m"])
            rect_from_left = np.array(stereo["R1"], float)
            calibration = stereo
        r_tl = np.array(thermal["R"], float).reshape(3, 3)
        t_tl = np.array(thermal["T"], float).reshape(3)
        # X_t = R_tl X_left = R_tl R1^T X_rect
        return cls(
            image_size=size,
            P1=p1,
            P2=p2,
            baseline_m=baseline,
            thermal_size=tuple(int(v) for v in thermal["image_size"]),
            thermal_K=np.array(thermal["K"], float).reshape(3, 3),
            thermal_dist=np.array(thermal.get("dist", [0, 0, 0, 0, 0]), float).reshape(-1),
            R=r_tl @ rect_from_left.T,
            T=t_tl,
            stereo_calibration=calibration,
        )

    def project_to_thermal(self, points_rect: np.ndarray) -> np.ndarray:
        """(N, 3) rectified-left points -> (N, 2) thermal pixel coordinates (x, y)."""
        if len(points_rect) == 0:
            return np.zeros((0, 2))
        rvec, _ = cv2.Rodrigues(self.R)
        uv, _ = cv2.projectPoints(
            np.asarray(points_rect, np.float64).reshape(-1, 1, 3),
            rvec,
            self.T.reshape(3, 1),
            self.thermal_K,
            self.thermal_dist,
        )
        return uv.reshape(-1, 2)

    def depth_in_thermal(self, points_rect: np.ndarray) -> np.ndarray:
        return (np.asarray(points_rect) @ self.R.T + self.T)[:, 2]


# ------------------------------------------------------------------------------------- image helpers


def canopy_mask(rgb: np.ndarray, config: ThermalConfig) -> np.ndarray:
    """Boolean canopy mask of an RGB image from the HSV thresholds."""
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)  # OpenCV: H 0-179 (degrees / 2), S and V 0-255
    lower = np.array([config.hue[0], config.sat_min, config.val_min], np.uint8)
    upper = np.array([config.hue[1], 255, 255], np.uint8)
    mask = cv2.inRange(hsv, lower, upper) > 0
    # drop speckle: an opening of 3 px keeps leaves, removes single green soil grains
    mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0
    return mask


def sharpen_laplacian(gray: np.ndarray, amount: float, presmooth_sigma: float = 0.0) -> np.ndarray:
    """Laplacian sharpening I - amount * Laplacian(I), after an optional Gaussian pre-smoothing."""
    if presmooth_sigma > 0:
        gray = cv2.GaussianBlur(gray, (0, 0), presmooth_sigma)
    lap = cv2.Laplacian(gray.astype(np.float32), cv2.CV_32F, ksize=3)
    return np.clip(gray.astype(np.float32) - amount * lap, 0, 255).astype(np.uint8)


def excess_green(rgb: np.ndarray) -> np.ndarray:
    """2G - R - B on chromaticities: high on vegetation, ~0 on soil and grey surfaces."""
    f = rgb.astype(np.float32)
    total = f.sum(axis=2) + 1e-3
    r, g, b = f[..., 0] / total, f[..., 1] / total, f[..., 2] / total
    return 2.0 * g - r - b


def ssim_masked(a: np.ndarray, b: np.ndarray, mask: np.ndarray, sigma: float = 1.5) -> float:
    """Mean SSIM (Gaussian window) of two [0, 1] images over ``mask``."""
    c1, c2 = 0.01**2, 0.03**2
    blur = lambda x: cv2.GaussianBlur(x, (0, 0), sigma)  # noqa: E731
    mu_a, mu_b = blur(a), blur(b)
    var_a = blur(a * a) - mu_a * mu_a
    var_b = blur(b * b) - mu_b * mu_b
    cov = blur(a * b) - mu_a * mu_b
    ssim = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a**2 + mu_b**2 + c1) * (var_a + var_b + c2))
    return float(ssim[mask].mean()) if mask.any() else -1.0


def _normalise(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    values = image[mask]
    if values.size == 0:
        return np.zeros_like(image, dtype=np.float32)
    lo, hi = np.percentile(values, [1, 99])
    return np.clip((image - lo) / max(hi - lo, 1e-6), 0, 1).astype(np.float32)


def sample_bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Sample a float image at (N, 2) sub-pixel (x, y) positions; NaN outside (or next to a NaN)."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    h, w = image.shape[:2]
    out = np.full(len(uv), np.nan, np.float32)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    if not inside.any():
        return out
    x, y = uv[inside, 0], uv[inside, 1]
    x0 = np.minimum(np.floor(x).astype(int), w - 2)
    y0 = np.minimum(np.floor(y).astype(int), h - 2)
    fx, fy = x - x0, y - y0
    img = image.astype(np.float64)
    top = img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx
    bottom = img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx
    out[inside] = (top * (1 - fy) + bottom * fy).astype(np.float32)
    return out


# ------------------------------------------------------------------------------------- registration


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


@dataclass
class DenseGrid:
    """Left-image grid (every ``step`` px) with where each grid pixel's surface projects in the thermal
    image (calibrated geometry), its canopy greenness and the canopy region used for the SSIM."""

    step: int
    map_x: np.ndarray  # float32 (gh, gw) thermal x, -1 where unknown
    map_y: np.ndarray
    green: np.ndarray
    region: np.ndarray


def _grid_points(disparity: np.ndarray, geometry: FusionGeometry, step: int):
    """Rectified-left 3D points of a disparity map sampled every ``step`` px: (rows, cols, (gh, gw, 3), valid)."""
    h, w = disparity.shape
    rows, cols = np.arange(step // 2, h, step), np.arange(step // 2, w, step)
    d = disparity[np.ix_(rows, cols)].astype(np.float64)
    valid = np.isfinite(d) & (d > 0.5)
    fx, fy = geometry.P1[0, 0], geometry.P1[1, 1]
    cx, cy = geometry.P1[0, 2], geometry.P1[1, 2]
    z = np.where(valid, geometry.focal_px * geometry.baseline_m / np.where(valid, d, 1.0), 0.0)
    cc, rr = np.meshgrid(cols, rows)
    return rows, cols, np.stack([(cc - cx) * z / fx, (rr - cy) * z / fy, z], axis=-1), valid


def thermal_depth_buffer(points_rect: np.ndarray, geometry: FusionGeometry) -> np.ndarray:
    """Nearest surface depth (thermal frame) per thermal pixel from a dense cloud, spread by a 3x3
    minimum so sparse splats leave no holes; inf where nothing lands. The thermal camera sits beside the
    colour camera, so a surface the left camera sees may be hidden behind a leaf in the thermal view."""
    tw, th = geometry.thermal_size
    zbuf = np.full((th, tw), np.inf, np.float32)
    if len(points_rect) == 0:
        return zbuf
    uv = np.rint(geometry.project_to_thermal(points_rect)).astype(np.int64)
    z = geometry.depth_in_thermal(points_rect).astype(np.float32)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < tw) & (uv[:, 1] >= 0) & (uv[:, 1] < th) & (z > 0)
    index, depth = uv[inside, 1] * tw + uv[inside, 0], z[inside]
    order = np.lexsort((depth, index))  # by pixel, nearest first
    first = np.ones(len(order), bool)
    first[1:] = index[order][1:] != index[order][:-1]
    zbuf.ravel()[index[order][first]] = depth[order][first]
    return cv2.erode(zbuf, np.ones((3, 3), np.uint8))  # erode = local minimum


def visible_in_thermal(
    points_rect: np.ndarray, zbuf: np.ndarray, geometry: FusionGeometry, tolerance_m: float
) -> np.ndarray:
    if len(points_rect) == 0:
        return np.zeros(0, bool)
    th, tw = zbuf.shape
    uv = np.rint(geometry.project_to_thermal(points_rect)).astype(np.int64)
    z = geometry.depth_in_thermal(points_rect)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < tw) & (uv[:, 1] >= 0) & (uv[:, 1] < th)
    nearest = np.full(len(z), np.inf)
    nearest[inside] = zbuf[uv[inside, 1], uv[inside, 0]]
    return inside & (z <= nearest + tolerance_m)


def dense_grid(
    left_rect: np.ndarray,
    canopy: np.ndarray,
    disparity: np.ndarray,
    geometry: FusionGeometry,
    step: int,
    zbuf: np.ndarray | None = None,
    occlusion_tolerance_m: float = 0.02,
) -> DenseGrid:
    rows, cols, pts, valid = _grid_points(disparity, geometry, step)
    if zbuf is not None:  # surfaces hidden from the thermal camera would compare a leaf with soil
        visible = np.zeros_like(valid)
        visible[valid] = visible_in_thermal(pts[valid], zbuf, geometry, occlusion_tolerance_m)
        valid &= visible
    map_x = np.full(valid.shape, -1.0, np.float32)
    map_y = np.full(valid.shape, -1.0, np.float32)
    uv = geometry.project_to_thermal(pts[valid])
    map_x[valid], map_y[valid] = uv[:, 0], uv[:, 1]
    # greenness sampled at exactly the grid pixels (a light blur keeps pixel noise out of the SSIM)
    green = excess_green(cv2.GaussianBlur(left_rect, (0, 0), 0.5 * step))[np.ix_(rows, cols)]
    canopy_grid = canopy[np.ix_(rows, cols)].astype(np.uint8)
    region = (cv2.dilate(canopy_grid, np.ones((5, 5), np.uint8)) > 0) & valid
    return DenseGrid(step, map_x, map_y, green.astype(np.float32), region)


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
    t0 = time.perf_counter()
    fb = geometry.focal_px * geometry.baseline_m
    z_lo, z_hi = config.depth_range_m
    left_px, right_px = match_left_right(left_rect, right_rect, config, (fb / z_hi, fb / z_lo))
    timings["features_s"] = time.perf_counter() - t0
    if len(left_px) < config.min_matches:
        raise ReconstructionError(
            f"thermal registration: only {len(left_px)} canopy feature matches between "
            f"left and right (need {config.min_matches}); too little texture or "
            "canopy in view, or the HSV thresholds miss the canopy"
        )
    t0 = time.perf_counter()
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
    timings["homography_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    if dense is None:
        raise ReconstructionError("thermal registration: the SSIM refinement needs the dense stereo grid")
    # SSIM between the colour image's canopy greenness and the thermal image (cool = bright) sampled where
    # each left pixel's surface projects (dense stereo depth): unlike a warp by one homography this has no
    # parallax between leaves at different heights, so the optimum is the true offset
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

    unrefined = score(0.0, 0.0)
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
    # sub-step: a parabola through the best fine sample and its neighbours, per axis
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
    timings["ssim_refine_s"] = time.perf_counter() - t0
    ssim_best, dx, dy = best
    H_refined = H @ _translation(-dx, -dy)
    flags = []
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
        matches=int(len(in_front)),
        triangulated=int(in_front.sum()),
        inliers=int(inliers.sum()),
        transfer_rms_px=transfer_rms,
        control_point_error_px=cp_error,
        flags=flags,
        timings_s=timings,
    )


# ------------------------------------------------------------------------------ temperature cloud


def two_means_1d(values: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Exact 2-cluster k-means of 1-D values (best split of the sorted values).

    Returns (labels 0 = lower cluster / 1 = upper, lower centroid, upper centroid)."""
    values = np.asarray(values, float)
    n = len(values)
    if n < 2:
        return np.zeros(n, int), float(values.mean()) if n else math.nan, math.nan
    order = np.argsort(values, kind="stable")
    s = values[order]
    csum, csq = np.cumsum(s), np.cumsum(s * s)
    k = np.arange(1, n)  # size of the lower cluster
    lower_ss = csq[k - 1] - csum[k - 1] ** 2 / k
    upper_ss = (csq[-1] - csq[k - 1]) - (csum[-1] - csum[k - 1]) ** 2 / (n - k)
    split = int(k[np.argmin(lower_ss + upper_ss)])
    labels = np.empty(n, int)
    labels[order[:split]] = 0
    labels[order[split:]] = 1
    return labels, float(s[:split].mean()), float(s[split:].mean())


def kmeans_filter(temperatures: np.ndarray, groups: np.ndarray, config: ThermalConfig) -> np.ndarray:
    """Keep-mask: within each group, drop the smaller of two temperature clusters when they are at
    least ``kmeans_min_separation_c`` apart (soil seen through or beside leaves)."""
    keep = np.ones(len(temperatures), bool)
    if not config.kmeans:
        return keep
    scope = groups if config.kmeans_scope == "plant" else np.zeros(len(temperatures), int)
    for group in np.unique(scope):
        if group < 0:
            continue
        index = np.nonzero(scope == group)[0]
        if len(index) < 10:
            continue
        labels, low, high = two_means_1d(temperatures[index])
        if not high - low >= config.kmeans_min_separation_c:
            continue
        minority = 0 if (labels == 0).sum() < (labels == 1).sum() else 1
        keep[index[labels == minority]] = False
    return keep


@dataclass
class WetReference:
    temp_c: float
    std_c: float
    region_thermal_px: tuple[int, int, int, int]
    source: str  # "configured" | "detected"


def find_wet_reference(
    thermal: np.ndarray, canopy_in_thermal: np.ndarray, air_temp_c: float, config: ThermalConfig
) -> WetReference:
    """The wet reference's temperature: a configured thermal region, or the coldest uniform window
    that is not canopy and is colder than the air. Raises ``ReconstructionError`` if none is in view."""
    h, w = thermal.shape
    if config.wet_region_thermal_px is not None:
        x0, y0, x1, y1 = (int(v) for v in config.wet_region_thermal_px)
        if not (0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h):
            raise ReconstructionError(
                f"CWSI: the configured wet reference region {config.wet_region_thermal_px} "
                f"lies outside the {w}x{h} thermal image"
            )
        patch = thermal[y0:y1, x0:x1]
        patch = patch[np.isfinite(patch)]
        if patch.size == 0:
            raise ReconstructionError("CWSI: the configured wet reference region has no valid temperatures")
        ref = WetReference(float(np.median(patch)), float(patch.std()), (x0, y0, x1, y1), "configured")
        if ref.std_c > 3 * config.wet_max_std_c:
            raise ReconstructionError(
                f"CWSI: the configured wet reference region is not uniform "
                f"(std {ref.std_c:.2f} degC): is the reference in view?"
            )
        return ref
    win = config.wet_window_px
    t = np.nan_to_num(thermal.astype(np.float64), nan=1e6)
    mean = cv2.boxFilter(t, -1, (win, win), normalize=True, borderType=cv2.BORDER_REFLECT)
    mean_sq = cv2.boxFilter(t * t, -1, (win, win), normalize=True, borderType=cv2.BORDER_REFLECT)
    std = np.sqrt(np.maximum(mean_sq - mean * mean, 0))
    canopy_share = cv2.boxFilter(canopy_in_thermal.astype(np.float64), -1, (win, win), normalize=True)
    half = win // 2
    candidates = (std <= config.wet_max_std_c) & (canopy_share < 0.05)
    candidates[: half + 1] = candidates[-half - 1 :] = False  # whole window inside the image
    candidates[:, : half + 1] = candidates[:, -half - 1 :] = False
    candidates &= mean < air_temp_c - config.wet_min_depression_c
    if not candidates.any():
        raise ReconstructionError(
            f"CWSI: no wet reference in view (no uniform non-canopy patch of {win}x{win} px colder than "
            f"the air {air_temp_c:.1f} degC - {config.wet_min_depression_c} degC); configure "
            "wet_region_thermal_px or bring the reference into the thermal view"
        )
    scored = np.where(candidates, mean, np.inf)
    y, x = np.unravel_index(int(np.argmin(scored)), scored.shape)
    region = (int(x - half), int(y - half), int(x + half + 1), int(y + half + 1))
    patch = thermal[region[1] : region[3], region[0] : region[2]]
    return WetReference(float(np.median(patch)), float(np.std(patch)), region, "detected")


def cwsi_values(temps: np.ndarray, t_wet: float, t_dry: float) -> tuple[np.ndarray, int, int]:
    """Clipped CWSI per point and the counts clipped below 0 and above 1."""
    if not t_dry > t_wet:
        raise ReconstructionError(f"CWSI: T_dry {t_dry:.2f} degC is not above T_wet {t_wet:.2f} degC")
    raw = (np.asarray(temps, float) - t_wet) / (t_dry - t_wet)
    return np.clip(raw, 0.0, 1.0), int((raw < 0).sum()), int((raw > 1).sum())


def ground_pixels(
    points: np.ndarray, pixels: np.ndarray, shape: tuple[int, int], config: ThermalConfig
) -> np.ndarray:
    """Boolean image of the stereo pixels on the floor: the largest plane of the cloud (RANSAC), kept
    only when it holds at least ``min_ground_share`` of the points (else no floor is in view)."""
    from host.cloud import fit_plane_ransac

    mask = np.zeros(shape, bool)
    if len(points) < 1000:
        return mask
    rng = np.random.default_rng(0)
    sample = points[rng.choice(len(points), min(len(points), 20_000), replace=False)]
    normal, d, inliers = fit_plane_ransac(sample, config.ground_tolerance_m, iterations=200, seed=0)
    if inliers.mean() < config.min_ground_share:
        return mask
    on_plane = np.abs(points @ normal + d) <= config.ground_tolerance_m
    mask[pixels[on_plane, 0], pixels[on_plane, 1]] = True
    # the few floor pixels the stereo left without depth lie among floor pixels: close them in
    return cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((7, 7), np.uint8)) > 0


def splat_mask(uv: np.ndarray, size: tuple[int, int], grow_px: int = 3) -> np.ndarray:
    """Boolean (h, w) mask of the pixels hit by (N, 2) x, y positions, closed and grown by ``grow_px``."""
    w, h = size
    mask = np.zeros((h, w), np.uint8)
    cells = np.rint(uv).astype(np.int64)
    inside = (cells[:, 0] >= 0) & (cells[:, 0] < w) & (cells[:, 1] >= 0) & (cells[:, 1] < h)
    mask[cells[inside, 1], cells[inside, 0]] = 1
    kernel = np.ones((2 * grow_px + 1, 2 * grow_px + 1), np.uint8)
    return cv2.dilate(cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel), kernel) > 0


def _min_plant_coverage(
    canopy: np.ndarray, label_image: np.ndarray, stereo_px: np.ndarray, small: np.ndarray
) -> float:
    """The lowest share, over the plants, of canopy pixels the stereo matched: a plant matched only in
    part is a biased sample of its leaves (the thermal side's losses are ``canopy_seen_in_thermal``)."""
    pixels = np.bincount(label_image[canopy], minlength=len(small))
    points = np.bincount(label_image[stereo_px[:, 0], stereo_px[:, 1]], minlength=len(small))
    # a region the stereo did not match at all (< 5 %) is no plant in depth range (a far background
    # the colour rule took for canopy); it gives no points and cannot bias the mean
    plants = [k for k in range(1, len(small)) if not small[k] and points[k] > 0.05 * pixels[k] > 0]
    return float(min(points[k] / pixels[k] for k in plants)) if plants else 0.0


def capture_quality(
    registration: Registration,
    counts: dict[str, int],
    canopy_fraction: float,
    wet: WetReference,
    t_dry: float,
    config: ThermalConfig,
) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """Self-checks of one fused capture: registration (SSIM of the refined offset, offset inside the
    search, homography inlier residual), canopy fraction, the share of it the stereo matched (overall
    and for the worst plant) and the share of that the thermal camera saw,
    and the references (wet patch spread, dry-wet span). Returns ({check: value, limit, passed}, reasons)."""
    span = config.offset_search_px
    offset = max(abs(v) for v in registration.offset_px)
    seen = counts["canopy_seen"] / max(counts["canopy_points"], 1)
    coverage = counts["canopy_stereo_pixels"] / max(counts["canopy_pixels"], 1)
    checks = {
        "registration_ssim": (registration.ssim, config.min_registration_ssim, "min"),
        "registration_offset_px": (offset, span - 1e-6, "max_open"),
        "registration_transfer_rms_px": (registration.transfer_rms_px, 3 * config.ransac_px, "max"),
        "canopy_fraction": (
            canopy_fraction,
            [config.min_canopy_fraction, config.max_canopy_fraction],
            "range",
        ),
        "canopy_seen_in_thermal": (seen, config.min_canopy_seen, "min"),
        "canopy_stereo_coverage": (coverage, config.min_canopy_coverage, "min"),
        "min_plant_coverage": (counts["min_plant_coverage"], config.min_plant_coverage, "min"),
        "wet_reference_std_c": (
            wet.std_c,
            config.wet_max_std_c * (3 if wet.source == "configured" else 1),
            "max",
        ),
        "reference_span_c": (t_dry - wet.temp_c, config.min_reference_span_c, "min"),
        # a leaf cannot evaporate more than a wet surface: most of the canopy is warmer than T_wet,
        # else the "reference" found is a leaf or the reference is not wet
        "canopy_colder_than_wet_share": (
            counts["below_wet_share"],
            config.max_below_wet_share,
            "max",
        ),
    }
    quality, reasons = {}, []
    for name, (value, limit, kind) in checks.items():
        value = float(value)
        if kind == "min":
            passed = value >= limit
        elif kind == "max":
            passed = value <= limit
        elif kind == "max_open":
            passed = value < limit
        else:
            passed = limit[0] <= value <= limit[1]
        passed = passed and math.isfinite(value)
        quality[name] = {"value": round(value, 4), "limit": limit, "passed": bool(passed)}
        if not passed:
            reasons.append(f"{name} {value:.3f} outside its limit {limit}")
    return quality, reasons


@dataclass
class CaptureResult:
    summary: dict[str, Any]
    points: np.ndarray  # (N, 3) rectified left frame, metres
    colors: np.ndarray  # (N, 3) RGB
    temperature_c: np.ndarray  # (N,)
    cwsi: np.ndarray  # (N,)
    pixels: np.ndarray  # (N, 2) row, col in the rectified left image
    thermal_px: np.ndarray  # (N, 2) x, y in the thermal image where each temperature was sampled
    registration: Registration
    thermal_on_left: np.ndarray  # the thermal image warped onto the rectified left image
    left_rect: np.ndarray


def check_same_trigger(frames: dict[str, dict[str, Any]], max_skew_ms: float) -> dict[str, Any]:
    """Frames of one capture must come from one trigger; their capture times within ``max_skew_ms``."""
    ids = {name: meta.get("trigger_id") for name, meta in frames.items()}
    if len({v for v in ids.values()}) != 1 or None in ids.values():
        raise ReconstructionError(
            f"thermal fusion: frames come from different triggers {ids}; "
            "a thermal image is only fused with the colour pair of its own trigger"
        )
    times = [meta["capture_ns"] for meta in frames.values() if meta.get("capture_ns") is not None]
    skew_ms = (max(times) - min(times)) / 1e6 if len(times) > 1 else 0.0
    if skew_ms > max_skew_ms:
        raise ReconstructionError(
            f"thermal fusion: capture times of one trigger differ by {skew_ms:.0f} ms "
            f"(> {max_skew_ms:.0f} ms): the rig moved or a frame is stale"
        )
    return {"trigger_id": next(iter(ids.values())), "skew_ms": skew_ms}


def process_capture(
    left: np.ndarray,
    right: np.ndarray,
    thermal: np.ndarray,
    geometry: FusionGeometry,
    air_temp_c: float,
    config: ThermalConfig | None = None,
    frames_meta: dict[str, dict[str, Any]] | None = None,
    control_points: tuple[np.ndarray, np.ndarray] | None = None,
) -> CaptureResult:
    """Fuse one capture (RGB left/right, thermal degC) into a temperature + CWSI cloud."""
    from host.cloud import statistical_outlier_removal
    from host.stereo import reconstruct_pair

    config = config or ThermalConfig()
    timings: dict[str, float] = {}
    trigger = check_same_trigger(frames_meta, config.max_trigger_skew_ms) if frames_meta else {}
    if thermal.ndim != 2 or (thermal.shape[1], thermal.shape[0]) != tuple(geometry.thermal_size):
        raise ReconstructionError(
            f"thermal fusion: thermal image {thermal.shape} does not match the thermal "
            f"calibration {geometry.thermal_size}"
        )
    if left.shape != right.shape or (left.shape[1], left.shape[0]) != tuple(geometry.image_size):
        raise ReconstructionError(
            f"thermal fusion: colour images {left.shape}/{right.shape} do not match the "
            f"stereo calibration {geometry.image_size}"
        )
    # rectify (the sim publishes rectified pairs) and build the stereo cloud; host.stereo wants BGR
    t0 = time.perf_counter()
    left_bgr, right_bgr = cv2.cvtColor(left, cv2.COLOR_RGB2BGR), cv2.cvtColor(right, cv2.COLOR_RGB2BGR)
    if geometry.stereo_calibration is not None:
        from host.stereo import rectify_pair

        left_bgr, right_bgr = rectify_pair(left_bgr, right_bgr, geometry.stereo_calibration)
    left_rect = cv2.cvtColor(left_bgr, cv2.COLOR_BGR2RGB)
    right_rect = cv2.cvtColor(right_bgr, cv2.COLOR_BGR2RGB)
    timings["rectify_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    products = reconstruct_pair(
        left_bgr,
        right_bgr,
        focal_px=geometry.focal_px,
        baseline_m=geometry.baseline_m,
        cx=float(geometry.P1[0, 2]),
        cy=float(geometry.P1[1, 2]),
        match_depth_range_m=config.depth_range_m,
        depth_range_m=config.depth_range_m,
        use_filled=False,
    )
    timings["stereo_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    canopy = canopy_mask(left_rect, config)
    # geometry before colour: whatever the colour rule says, a pixel on the floor plane is not canopy
    # (a sandy or yellowish soil passes a green hue rule)
    ground = ground_pixels(products.points, products.pixels, canopy.shape, config)
    canopy &= ~ground
    dense_disparity = products.result.filled
    if dense_disparity is None:
        from host.stereo import fill_disparity_holes

        dense_disparity = fill_disparity_holes(
            np.nan_to_num(products.result.disparity), products.result.valid
        )
    # the depth buffer needs a little more than one sample per thermal pixel, not every colour pixel
    zbuf_step = max(1, int(geometry.image_size[0] / geometry.thermal_size[0] / 1.5))
    _, _, all_points, all_valid = _grid_points(dense_disparity, geometry, zbuf_step)
    zbuf = thermal_depth_buffer(all_points[all_valid], geometry)
    grid_step = max(1, int(round(geometry.image_size[0] / geometry.thermal_size[0])))
    dense = dense_grid(
        left_rect, canopy, dense_disparity, geometry, grid_step, zbuf, config.occlusion_tolerance_m
    )
    timings["dense_grid_s"] = time.perf_counter() - t0

    registration = register_capture(left_rect, right_rect, thermal, geometry, config, control_points, dense)
    timings.update(registration.timings_s)

    t0 = time.perf_counter()
    rows, cols = products.pixels[:, 0], products.pixels[:, 1]
    on_canopy = canopy[rows, cols]
    points, colors, pixels = (
        products.points[on_canopy],
        products.colors[on_canopy],
        products.pixels[on_canopy],
    )
    if len(points) < config.min_matches:
        raise ReconstructionError(f"thermal fusion: only {len(points)} stereo points on the canopy")
    stereo_canopy_px = pixels  # every canopy pixel the stereo matched, before the thermal side drops any
    dx, dy = registration.offset_px
    thermal_px = geometry.project_to_thermal(points) + np.array([dx, dy])
    canopy_splat = thermal_px.copy()  # where the canopy lies in the thermal image, parallax included
    temps = sample_bilinear(thermal, thermal_px)
    in_view = np.isfinite(temps)
    # a lower leaf the left camera sees but the thermal camera sees through an upper one gets no temperature
    unoccluded = visible_in_thermal(points, zbuf, geometry, config.occlusion_tolerance_m)
    seen = in_view & unoccluded
    counts = {
        "stereo_points": int(len(products.points)),
        "canopy_points": int(len(points)),
        "outside_thermal_view": int((~in_view).sum()),
        "occluded_in_thermal": int((in_view & ~unoccluded).sum()),
    }
    counts["canopy_seen"] = int(seen.sum())
    points, colors, pixels, temps, thermal_px = (a[seen] for a in (points, colors, pixels, temps, thermal_px))
    timings["sample_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    keep = statistical_outlier_removal(points, config.outlier_neighbours, config.outlier_std_ratio)
    counts["outliers_removed"] = int((~keep).sum())
    points, colors, pixels, temps, thermal_px = (a[keep] for a in (points, colors, pixels, temps, thermal_px))
    timings["outliers_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    # plants = connected canopy regions of the left image
    closed = cv2.morphologyEx(canopy.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((9, 9), np.uint8))
    n_labels, label_image, stats, _ = cv2.connectedComponentsWithStats(closed, connectivity=8)
    labels = label_image[pixels[:, 0], pixels[:, 1]]
    small = stats[:, cv2.CC_STAT_AREA] < config.min_plant_pixels
    labels = np.where(small[labels], -1, labels)
    keep = kmeans_filter(temps, labels, config)
    removed = int((~keep).sum())
    counts["kmeans_removed"] = removed
    flags = list(registration.flags)
    if len(temps) and removed / len(temps) > config.kmeans_max_removed:
        flags.append(
            f"k-means removed {removed} of {len(temps)} points ({removed / len(temps):.0%}): "
            "check registration and the canopy thresholds"
        )
    points, colors, pixels, temps, thermal_px, labels = (
        a[keep] for a in (points, colors, pixels, temps, thermal_px, labels)
    )
    timings["kmeans_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    tw, th = geometry.thermal_size
    # the canopy in the thermal view: the homography warp of the mask, and (since one homography cannot
    # hold leaves at different heights seen from 12-20 cm away) the canopy points projected in 3D
    canopy_in_thermal = (
        cv2.warpPerspective(
            canopy.astype(np.uint8), np.linalg.inv(registration.homography), (tw, th), flags=cv2.INTER_NEAREST
        )
        > 0
    ) | splat_mask(canopy_splat, (tw, th))
    wet = find_wet_reference(thermal, canopy_in_thermal, air_temp_c, config)
    t_dry = air_temp_c + config.dry_offset_c
    if wet.temp_c > air_temp_c - config.wet_min_depression_c:
        flags.append(
            f"wet reference {wet.temp_c:.2f} degC is not below the air {air_temp_c:.2f} degC: "
            "is the reference wet and in the configured region?"
        )
    cwsi, clipped_low, clipped_high = cwsi_values(temps, wet.temp_c, t_dry)
    counts["below_wet_share"] = clipped_low / max(len(cwsi), 1)
    share_clipped = (clipped_low + clipped_high) / max(len(cwsi), 1)
    if share_clipped > config.cwsi_clip_warn:
        flags.append(f"{share_clipped:.0%} of the CWSI values were clipped to [0, 1]")
    timings["cwsi_s"] = time.perf_counter() - t0

    thermal_on_left = cv2.warpPerspective(
        thermal.astype(np.float32),
        registration.homography,
        tuple(geometry.image_size),
        flags=cv2.INTER_LINEAR,
        borderValue=float("nan"),
    )
    # every stereo point is one left pixel, whose footprint grows with depth^2: weighting by it makes
    # the means area means of the canopy, not over-weighting the tall leaves nearest the camera
    area = np.maximum(points[:, 2], 1e-3) ** 2 if len(points) else np.zeros(0)
    plants = []
    for label in np.unique(labels[labels >= 0]):
        sel = labels == label
        plants.append(
            {
                "plant": int(label),
                "points": int(sel.sum()),
                "mean_temp_c": float(np.average(temps[sel], weights=area[sel])),
                "cwsi": float(np.average(cwsi[sel], weights=area[sel])),
                "centre_m": [float(v) for v in points[sel].mean(axis=0)],
            }
        )
    canopy_mean_t = float(np.average(temps, weights=area)) if len(temps) else math.nan
    # the left image's first columns (up to the largest disparity) have no match in the right one:
    # coverage counts only where stereo can exist
    matchable = canopy.copy()
    matchable[:, : int(products.pixels[:, 1].min())] = False
    counts["canopy_pixels"] = int(matchable.sum())
    counts["canopy_stereo_pixels"] = int(len(stereo_canopy_px))
    counts["min_plant_coverage"] = _min_plant_coverage(matchable, label_image, stereo_canopy_px, small)
    quality, reasons = capture_quality(registration, counts, float(canopy.mean()), wet, t_dry, config)
    summary = {
        **trigger,
        "points": int(len(points)),
        **counts,
        "air_temp_c": float(air_temp_c),
        "t_dry_c": float(t_dry),
        "t_wet_c": wet.temp_c,
        "wet_reference": asdict(wet),
        "canopy_mean_temp_c": canopy_mean_t,
        "canopy_cwsi": float(np.average(cwsi, weights=area)) if len(cwsi) else math.nan,
        "canopy_cwsi_of_mean_temp": (canopy_mean_t - wet.temp_c) / (t_dry - wet.temp_c),
        "cwsi_clipped_low": clipped_low,
        "cwsi_clipped_high": clipped_high,
        "registration": {k: v for k, v in registration.to_dict().items() if k not in ("timings_s",)},
        "plants": plants,
        "flags": flags,
        "ok": not flags,
        "quality": quality,
        "trustworthy": not flags and not reasons,
        "reasons": flags + reasons,
        "timings_s": {k: round(v, 4) for k, v in timings.items()},
    }
    log.info(
        "thermal capture fused",
        trigger_id=trigger.get("trigger_id"),
        points=len(points),
        canopy_cwsi=round(summary["canopy_cwsi"], 4),
        t_wet_c=round(wet.temp_c, 2),
        offset_px=[round(dx, 2), round(dy, 2)],
        ssim=round(registration.ssim, 3),
        flags=len(flags),
    )
    return CaptureResult(
        summary=summary,
        points=points,
        colors=colors,
        temperature_c=temps,
        cwsi=cwsi,
        pixels=pixels,
        thermal_px=thermal_px,
        registration=registration,
        thermal_on_left=thermal_on_left,
        left_rect=left_rect,
    )


# -------------------------------------------------------------------------- calibration (thermal)


def thermal_to_gray(thermal: np.ndarray, invert: bool = False) -> np.ndarray:
    """8-bit rendering of a temperature image for target detection (heated board: warm = white)."""
    finite = thermal[np.isfinite(thermal)]
    lo, hi = np.percentile(finite, [1, 99]) if finite.size else (0.0, 1.0)
    gray = np.clip((np.nan_to_num(thermal, nan=lo) - lo) / max(hi - lo, 1e-6) * 255.0, 0, 255).astype(
        np.uint8
    )
    return 255 - gray if invert else gray


def calibrate_thermal(
    views: list[tuple[str, np.ndarray, np.ndarray]],
    spec: Any,
    left_K: np.ndarray,
    left_dist: np.ndarray,
    *,
    invert_thermal: bool = False,
    flags: int = 0,
) -> dict:
    """Thermal intrinsics and the left-camera -> thermal extrinsics from (name, left RGB, thermal degC)
    views of a target both cameras see (a heated or high-emissivity-contrast chessboard/ChArUco).

    Returns ``{"K", "dist", "image_size", "R", "T", "rms_px", "stereo_rms_px", "views_used", ...}``;
    R/T map left-camera points into the thermal frame. Save it as the ``thermal`` section of the stereo
    calibration JSON.
    """
    from host.calibration import calibrate_camera, detect_board

    grays = [(name, thermal_to_gray(t, invert_thermal)) for name, _, t in views]
    intrinsics = calibrate_camera(grays, spec, flags, progress=False)
    intrinsics.pop("_views", None)
    k_t, d_t = np.array(intrinsics["K"]), np.array(intrinsics["dist"])
    object_points, left_points, thermal_points, used = [], [], [], []
    for (name, left, _), (_, gray) in zip(views, grays, strict=True):
        seen_left, seen_thermal = detect_board(left, spec), detect_board(gray, spec)
        if seen_left is None or seen_thermal is None:
            continue
        common, li, ti = np.intersect1d(seen_left.ids, seen_thermal.ids, return_indices=True)
        if len(common) < 6:
            continue
        object_points.append(seen_left.object_points[li].astype(np.float32))
        left_points.append(seen_left.image_points[li].astype(np.float32))
        thermal_points.append(seen_thermal.image_points[ti].astype(np.float32))
        used.append(name)
    if len(used) < 3:
        raise ReconstructionError(
            f"thermal calibration: the target was found in both cameras in only {len(used)} views (need 3)"
        )
    left_size = (views[0][1].shape[1], views[0][1].shape[0])
    result = cv2.stereoCalibrate(
        object_points,
        left_points,
        thermal_points,
        np.asarray(left_K, float),
        np.asarray(left_dist, float),
        k_t,
        d_t,
        left_size,
        flags=cv2.CALIB_FIX_INTRINSIC,
    )
    rms, rotation, translation = float(result[0]), result[5], result[6].reshape(3)
    log.info(
        "thermal calibrated",
        views=len(used),
        rms_px=round(rms, 3),
        intrinsics_rms_px=round(float(intrinsics["rms_px"]), 3) if "rms_px" in intrinsics else None,
    )
    return {
        "schema": "phenorig.thermal_calibration/1",
        "K": k_t.tolist(),
        "dist": d_t.reshape(-1).tolist(),
        "image_size": intrinsics["image_size"],
        "R": rotation.tolist(),
        "T": translation.tolist(),
        "stereo_rms_px": rms,
        "intrinsics": {k: v for k, v in intrinsics.items() if k not in ("K", "dist")},
        "views_used": used,
        "reference": "left camera (unrectified) -> thermal",
    }


# ---------------------------------------------------------------------------------- region statistics


def mask_region_stats(
    temperature: np.ndarray, mask_bgr: np.ndarray, colours: dict[int, tuple[int, int, int]]
) -> dict[int, dict[str, float]]:
    """Per-object temperature statistics over a colour-coded mask (ImageJ/IRimage convention).

    ``colours`` maps object number -> BGR colour of its pixels in ``mask_bgr``. Returns, per object,
    area (pixels), mean, min, max and sample standard deviation (degC).
    """
    if mask_bgr.shape[:2] != temperature.shape:
        raise ValueError(f"mask is {mask_bgr.shape[:2]}, temperature image is {temperature.shape}")
    out: dict[int, dict[str, float]] = {}
    for number, bgr in colours.items():
        selected = np.all(mask_bgr[..., :3] == np.asarray(bgr, dtype=mask_bgr.dtype), axis=-1)
        values = temperature[selected].astype(np.float64)
        if values.size == 0:
            out[number] = {"area": 0, "mean": math.nan, "min": math.nan, "max": math.nan, "std": math.nan}
            continue
        out[number] = {
            "area": int(values.size),
            "mean": float(values.mean()),
            "min": float(values.min()),
            "max": float(values.max()),
            "std": float(values.std(ddof=1)) if values.size > 1 else 0.0,
        }
    return out


# ------------------------------------------------------------------------------------------ products


def save_capture_products(result: CaptureResult, out_dir: Path, stem: str) -> dict[str, str]:
    """PLY (colour, temperature, cwsi per point), a PNG heat map, and the thermal overlay PNG."""
    from host.cloud import write_ply
    from host.pictures import _pyplot

    out_dir.mkdir(parents=True, exist_ok=True)
    ply = write_ply(
        out_dir / f"{stem}_cwsi.ply",
        result.points,
        result.colors,
        {"temperature": result.temperature_c.astype(np.float32), "cwsi": result.cwsi.astype(np.float32)},
    )
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(16, 5.2))
    axes[0].imshow(result.left_rect)
    overlay = result.thermal_on_left
    axes[0].imshow(np.ma.masked_invalid(overlay), cmap="inferno", alpha=0.45)
    axes[0].set_title(
        f"thermal on left (offset {result.registration.offset_px[0]:+.2f}, "
        f"{result.registration.offset_px[1]:+.2f} px, SSIM {result.registration.ssim:.3f})"
    )
    pts = result.points
    order = np.argsort(-pts[:, 2])  # draw the highest points (nearest the camera) last
    for ax, values, label, cmap, span in (
        (axes[1], result.temperature_c, "temperature (degC)", "inferno", None),
        (axes[2], result.cwsi, "CWSI", "RdYlBu_r", (0.0, 1.0)),
    ):
        sc = ax.scatter(
            pts[order, 0],
            -pts[order, 1],
            c=values[order],
            s=0.5,
            cmap=cmap,
            vmin=None if span is None else span[0],
            vmax=None if span is None else span[1],
        )
        ax.set_aspect("equal")
        ax.set_xlabel("x (m, left camera)")
        ax.set_ylabel("-y (m)")
        fig.colorbar(sc, ax=ax, label=label, shrink=0.8)
    s = result.summary
    axes[2].set_title(
        f"canopy CWSI {s['canopy_cwsi']:.3f} (T_wet {s['t_wet_c']:.2f}, T_dry {s['t_dry_c']:.2f} degC)"
    )
    axes[1].set_title(f"{s['points']} canopy points")
    fig.tight_layout()
    png = out_dir / f"{stem}_cwsi.png"
    fig.savefig(png, dpi=90)
    plt.close(fig)
    return {"ply": str(ply), "png": str(png)}


CSV_COLUMNS = (
    "step",
    "trigger_id",
    "capture_time",
    "points",
    "canopy_cwsi",
    "canopy_mean_temp_c",
    "t_wet_c",
    "t_dry_c",
    "air_temp_c",
    "illumination",
    "cwsi_clipped_low",
    "cwsi_clipped_high",
    "registration_offset_x_px",
    "registration_offset_y_px",
    "registration_ssim",
    "homography_transfer_rms_px",
    "control_point_error_px",
    "kmeans_removed",
    "outliers_removed",
    "flags",
    "trustworthy",
    "reasons",
    "error",
)


def write_run_csv(rows: list[dict[str, Any]], path: Path) -> Path:
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=CSV_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow(row)
    return path


def plot_cwsi_timeline(run_dirs: list[Path], out_png: Path) -> Path:
    """CWSI versus time across the runs of a day, with air temperature and illumination."""
    from host.pictures import _pyplot

    times, cwsi, air, light = [], [], [], []
    for run_dir in run_dirs:
        summary_path = Path(run_dir) / "products" / "thermal" / "thermal_summary.json"
        if not summary_path.exists():
            log.warning("run has no thermal summary; skipped", run=str(run_dir))
            continue
        for row in json.loads(summary_path.read_text()).get("captures", []):
            if row.get("error") or row.get("capture_ns") is None:
                continue
            times.append(row["capture_ns"] / 1e9)
            cwsi.append(row["canopy_cwsi"])
            air.append(row.get("air_temp_c"))
            light.append(row.get("illumination"))
    if not times:
        raise ReconstructionError("CWSI timeline: none of the runs has a processed thermal capture")
    import datetime as dt

    order = np.argsort(times)
    stamps = [dt.datetime.fromtimestamp(times[i], tz=dt.UTC) for i in order]
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(10, 4.5))
    ax.plot(stamps, [cwsi[i] for i in order], "o-", color="tab:blue", label="canopy CWSI")
    ax.set_ylabel("CWSI")
    ax.set_ylim(0, 1)
    ax.set_xlabel("time (UTC)")
    twin = ax.twinx()
    if any(a is not None for a in air):
        twin.plot(stamps, [air[i] for i in order], "s--", color="tab:red", label="air temperature (degC)")
        twin.set_ylabel("air temperature (degC)")
    if any(v is not None for v in light):
        third = ax.twinx()
        third.spines["right"].set_position(("axes", 1.12))
        third.plot(stamps, [light[i] for i in order], "^:", color="tab:orange", label="illumination")
        third.set_ylabel("illumination")
    fig.legend(loc="upper left")
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=90)
    plt.close(fig)
    return out_png


# ------------------------------------------------------------------------------------ recorded runs


def _illumination(meta: dict[str, Any]) -> Any:
    """The light level a sensor recorded with the frame (``environment.<sensor>.illuminance_lux``)."""
    recorded = {k: v for k, v in meta.items() if k != "ground_truth"}
    for key in ("illuminance_lux", "illumination"):
        value = _find_key(recorded, key)
        if value is not None:
            return value
    return None


def _find_key(obj: Any, key: str) -> Any:
    if isinstance(obj, dict):
        if key in obj:
            return obj[key]
        for value in obj.values():
            found = _find_key(value, key)
            if found is not None:
                return found
    return None


def _thermal_degc(matrix: np.ndarray, source: str) -> np.ndarray:
    """A recorded thermal frame must be degC: an 8-bit picture or kelvin values are refused."""
    from host.files.thermal import check_thermal_degc

    return check_thermal_degc(np.asarray(matrix), source)


def _load_calibration_file(path: Path) -> tuple[dict, dict]:
    data = json.loads(Path(path).read_text())
    if "stereo" in data and "thermal" in data:
        return data["stereo"], data["thermal"]
    if "thermal" in data:  # a stereo calibration record with the thermal section saved beside it
        return data, data["thermal"]
    raise ReconstructionError(f"{path}: no thermal calibration in it (expected a 'thermal' section)")


def geometry_from_sim_metadata(left_meta: dict, thermal_meta: dict) -> FusionGeometry:
    """The true geometry a simulated gantry run carries in its metadata (rectified pair)."""
    intr = left_meta.get("intrinsics") or {}
    baseline = _find_key({k: v for k, v in left_meta.items() if k != "ground_truth"}, "baseline_m")
    geometry = _find_key(thermal_meta.get("ground_truth") or {}, "thermal_geometry")
    t_intr = thermal_meta.get("intrinsics") or {}
    if not intr or baseline is None or geometry is None or not t_intr:
        raise ReconstructionError(
            "thermal fusion: no calibration given and the frames carry no simulated "
            "geometry (left intrinsics + baseline_m, thermal intrinsics + "
            "thermal_geometry); pass --calibration"
        )
    stereo = {
        "rectified": True,
        "image_size": [intr["width"], intr["height"]],
        "fx": intr["fx"],
        "fy": intr.get("fy", intr["fx"]),
        "cx": intr["cx"],
        "cy": intr["cy"],
        "baseline_m": baseline,
    }
    t_from_l = np.array(geometry["thermal_from_colour"], float)
    thermal = {
        "K": [[t_intr["fx"], 0, t_intr["cx"]], [0, t_intr["fy"], t_intr["cy"]], [0, 0, 1]],
        "dist": [0, 0, 0, 0, 0],
        "image_size": [t_intr["width"], t_intr["height"]],
        "R": t_from_l[:3, :3].tolist(),
        "T": t_from_l[:3, 3].tolist(),
    }
    return FusionGeometry.from_calibrations(stereo, thermal)


def process_thermal_run(
    run_dir: Path,
    *,
    calibration: Path | None = None,
    air_temp_c: float | None = None,
    config: ThermalConfig | dict | None = None,
) -> dict[str, Any]:
    """Fuse every capture of a recorded gantry run; writes ``products/thermal/`` and returns a summary."""
    from tqdm import tqdm

    from host.runs import load_run, write_json_atomic

    run = load_run(run_dir)
    config = config if isinstance(config, ThermalConfig) else ThermalConfig.from_dict(config)
    by_step: dict[Any, dict[str, dict]] = {}
    for frame in run.frames:
        if frame["stream"] in ("left", "right", "thermal"):
            by_step.setdefault(frame.get("step"), {})[frame["stream"]] = frame
    captures = {k: v for k, v in by_step.items() if "thermal" in v}
    if not captures:
        raise ReconstructionError(f"{run_dir}: no thermal frames")
    geometry_source = None
    geometry = None
    if calibration is None:
        for candidate in (Path(run_dir) / "calibration.json", Path(run_dir).parent / "calibration.json"):
            if candidate.exists():
                calibration = candidate
                break
    if calibration is not None:
        geometry = FusionGeometry.from_calibrations(*_load_calibration_file(calibration))
        geometry_source = str(calibration)
    out_dir = run.products / "thermal"
    out_dir.mkdir(parents=True, exist_ok=True)
    rows, results = [], []
    for step in tqdm(sorted(captures, key=lambda s: (s is None, s)), desc="thermal fusion", unit="capture"):
        frames = captures[step]
        row: dict[str, Any] = {
            "step": step,
            "trigger_id": frames["thermal"].get("trigger_id"),
            "capture_ns": frames["thermal"].get("capture_ns"),
        }
        if row["capture_ns"]:
            import datetime as dt

            row["capture_time"] = dt.datetime.fromtimestamp(row["capture_ns"] / 1e9, tz=dt.UTC).isoformat()
        try:
            if "left" not in frames or "right" not in frames:
                raise ReconstructionError(f"step {step}: thermal frame without its left/right colour pair")
            capture_geometry = geometry
            if capture_geometry is None:
                capture_geometry = geometry_from_sim_metadata(frames["left"], frames["thermal"])
                geometry_source = "simulated ground truth in the frame metadata"
            air = air_temp_c
            air_source = "argument"
            if air is None:
                for meta in (frames["thermal"], frames["left"]):
                    recorded = {k: v for k, v in meta.items() if k != "ground_truth"}
                    for key in ("air_temp_c", "air_temperature_c"):  # a sensor reading in the metadata
                        air = _find_key(recorded, key)
                        if air is not None:
                            break
                    if air is not None:
                        air_source = "frame metadata"
                        break
            if air is None:
                truth = frames["thermal"].get("ground_truth") or {}
                # the canopy section's air temperature (the scene's top-level value is its background's)
                air = _find_key(truth.get("canopy") or {}, "air_temp_c")
                if air is None:
                    air = _find_key(truth, "air_temp_c")
                air_source = "simulated ground truth"
            if air is None:
                raise ReconstructionError(
                    f"step {step}: no air temperature (no sensor reading in the metadata); pass --air-temp"
                )
            result = process_capture(
                run.image(frames["left"]),
                run.image(frames["right"]),
                _thermal_degc(run.image(frames["thermal"]), frames["thermal"].get("file", "thermal")),
                capture_geometry,
                float(air),
                config,
                frames_meta=frames,
            )
        except ReconstructionError as exc:
            log.error("thermal capture failed", run=str(run_dir), step=step, error=str(exc))
            row["error"] = str(exc)
            rows.append(row)
            continue
        s = result.summary
        files = save_capture_products(
            result, out_dir, f"step{step:04d}" if isinstance(step, int) else str(step)
        )
        reg = s["registration"]
        row.update(
            {
                "points": s["points"],
                "canopy_cwsi": s["canopy_cwsi"],
                "canopy_mean_temp_c": s["canopy_mean_temp_c"],
                "t_wet_c": s["t_wet_c"],
                "t_dry_c": s["t_dry_c"],
                "air_temp_c": s["air_temp_c"],
                "air_temp_source": air_source,
                "illumination": _illumination(frames["left"]),
                "cwsi_clipped_low": s["cwsi_clipped_low"],
                "cwsi_clipped_high": s["cwsi_clipped_high"],
                "registration_offset_x_px": reg["offset_px"][0],
                "registration_offset_y_px": reg["offset_px"][1],
                "registration_ssim": reg["ssim"],
                "homography_transfer_rms_px": reg["transfer_rms_px"],
                "control_point_error_px": reg["control_point_error_px"],
                "kmeans_removed": s["kmeans_removed"],
                "outliers_removed": s["outliers_removed"],
                "flags": "; ".join(s["flags"]),
                "trustworthy": s["trustworthy"],
                "reasons": "; ".join(s["reasons"]),
                "quality": s["quality"],
                "files": files,
                "plants": s["plants"],
                "timings_s": s["timings_s"],
            }
        )
        rows.append(row)
        results.append(result)
    csv_path = write_run_csv(rows, out_dir / "thermal_cwsi.csv")
    ok_rows = [r for r in rows if not r.get("error")]
    summary = {
        "run": str(run_dir),
        "captures": rows,
        "csv": str(csv_path),
        "geometry": geometry_source,
        "processed": len(ok_rows),
        "failed": len(rows) - len(ok_rows),
        "ok": bool(ok_rows) and len(ok_rows) == len(rows) and not any(r.get("flags") for r in ok_rows),
        "trustworthy": bool(ok_rows) and len(ok_rows) == len(rows) and all(r["trustworthy"] for r in ok_rows),
        "mean_canopy_cwsi": float(np.mean([r["canopy_cwsi"] for r in ok_rows])) if ok_rows else None,
    }
    write_json_atomic(out_dir / "thermal_summary.json", summary)
    if ok_rows:
        plot_cwsi_timeline([Path(run_dir)], out_dir / "cwsi_timeline.png")
    log.info(
        "thermal run processed", run=str(run_dir), processed=summary["processed"], failed=summary["failed"]
    )
    return summary


# ------------------------------------------------------------------------------ FLIR region tables


def flir_region_table(
    jpegs: list[Path],
    mask_bgr: np.ndarray,
    colours: dict[int, tuple[int, int, int]],
    params_by_image: dict[str, dict[str, float]] | None = None,
    overrides: dict[str, float | None] | None = None,
) -> list[dict[str, Any]]:
    """Per-object statistics of FLIR radiometric JPEGs over a colour-coded mask (one row per image and
    object, as IRimage's measurement tables): each image decoded with its own parameters, then
    ``params_by_image[stem]`` (a session's object parameters), then ``overrides``."""
    from agent.drivers.flir import read_flir_jpeg

    rows = []
    for path in jpegs:
        path = Path(path)
        image = read_flir_jpeg(path)
        params = {
            **((params_by_image or {}).get(path.stem) or {}),
            **{k: v for k, v in (overrides or {}).items() if v is not None},
        }
        stats = mask_region_stats(image.temperature(**params), mask_bgr, colours)
        for number, st in stats.items():
            rows.append(
                {
                    "Image": path.stem,
                    "Object": number,
                    "Obj_area": st["area"],
                    "Obj_mean_temp": round(st["mean"], 3),
                    "Obj_min_temp": round(st["min"], 3),
                    "Obj_max_temp": round(st["max"], 3),
                    "Obj_st_dev_temp": round(st["std"], 3),
                }
            )
    return rows


def read_irimage_parameters(path: Path) -> dict[str, dict[str, float]]:
    """IRimage's ``parameters.csv`` (Obj_emissivity, Obj_distance, Air_temp, Air_rel_hum, App_refl_temp)."""
    with open(path, newline="") as handle:
        return {
            row["Image"]: {
                "emissivity": float(row["Obj_emissivity"]),
                "object_distance_m": float(row["Obj_distance"]),
                "atmospheric_temp_c": float(row["Air_temp"]),
                "relative_humidity": float(row["Air_rel_hum"]),
                "reflected_temp_c": float(row["App_refl_temp"]),
            }
            for row in csv.DictReader(handle)
        }


def _cmd_regions(args: argparse.Namespace) -> int:
    from host.pictures import _pyplot

    mask = cv2.imread(str(args.mask), cv2.IMREAD_COLOR)
    if mask is None:
        raise ReconstructionError(f"cannot read mask {args.mask}")
    colours = {}
    for spec in args.object or ["1:255,0,0"]:
        number, _, bgr = spec.partition(":")
        colours[int(number)] = tuple(int(v) for v in bgr.split(","))
    params = read_irimage_parameters(Path(args.params)) if args.params else None
    overrides = {
        k: getattr(args, k)
        for k in (
            "emissivity",
            "object_distance_m",
            "reflected_temp_c",
            "atmospheric_temp_c",
            "relative_humidity",
        )
    }
    rows = flir_region_table([Path(p) for p in args.jpegs], mask, colours, params, overrides)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4))
    for number in colours:
        mine = [r for r in rows if r["Object"] == number]
        ax.errorbar(
            range(len(mine)),
            [r["Obj_mean_temp"] for r in mine],
            yerr=[r["Obj_st_dev_temp"] for r in mine],
            marker="o",
            capsize=3,
            label=f"object {number}",
        )
    images = [r["Image"] for r in rows if r["Object"] == next(iter(colours))]
    ax.set_xticks(range(len(images)), images, rotation=45, ha="right")
    ax.set_ylabel("mean temperature (degC)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=90)
    plt.close(fig)
    print(json.dumps({"rows": len(rows), "csv": str(out), "picture": str(out.with_suffix(".png"))}))
    return 0


# ---------------------------------------------------------------------------------------------- CLI


def _cmd_flir(args: argparse.Namespace) -> int:
    from agent.drivers.flir import read_flir_jpeg
    from agent.drivers.thermal import false_colour

    overrides = {
        k: getattr(args, k)
        for k in (
            "emissivity",
            "object_distance_m",
            "reflected_temp_c",
            "atmospheric_temp_c",
            "relative_humidity",
        )
    }
    image = read_flir_jpeg(args.jpeg)
    temperature = image.temperature(**overrides)
    out = Path(args.out) if args.out else Path(args.jpeg).with_suffix("")
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(f"{out}_degC.txt", temperature, fmt="%.3f", delimiter="\t")
    cv2.imwrite(f"{out}_degC.png", cv2.cvtColor(false_colour(temperature), cv2.COLOR_RGB2BGR))
    print(
        json.dumps(
            {
                "file": str(args.jpeg),
                "camera": image.info.get("camera_model"),
                "size": [int(temperature.shape[1]), int(temperature.shape[0])],
                "params": image.params.overridden(**overrides).to_dict(),
                "min_c": float(np.nanmin(temperature)),
                "max_c": float(np.nanmax(temperature)),
                "mean_c": float(np.nanmean(temperature)),
                "matrix": f"{out}_degC.txt",
                "picture": f"{out}_degC.png",
            },
            indent=2,
        )
    )
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    config = json.loads(Path(args.config).read_text()) if args.config else None
    summary = process_thermal_run(
        Path(args.run_dir),
        calibration=Path(args.calibration) if args.calibration else None,
        air_temp_c=args.air_temp,
        config=config,
    )
    brief = {k: v for k, v in summary.items() if k != "captures"}
    brief["captures"] = [
        {k: r.get(k) for k in ("step", "canopy_cwsi", "t_wet_c", "flags", "error")}
        for r in summary["captures"]
    ]
    print(json.dumps(brief, indent=2, default=str))
    return 0 if summary["ok"] else 1


def _cmd_timeline(args: argparse.Namespace) -> int:
    path = plot_cwsi_timeline([Path(p) for p in args.run_dirs], Path(args.out))
    print(json.dumps({"picture": str(path)}))
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from host.calibration import BoardSpec, load_calibration, save_calibration
    from host.runs import read_frame_file

    stereo = load_calibration(args.stereo)
    import glob

    lefts = sorted(Path(p) for p in glob.glob(args.left))
    thermals = sorted(Path(p) for p in glob.glob(args.thermal))
    if len(lefts) != len(thermals) or not lefts:
        raise ReconstructionError(
            f"thermal calibration: {len(lefts)} left and {len(thermals)} thermal images; "
            "they must pair up one to one"
        )
    views = [
        (p.stem, read_frame_file(p), read_frame_file(q).astype(np.float32))
        for p, q in zip(lefts, thermals, strict=True)
    ]
    spec = BoardSpec(kind=args.board, columns=args.columns, rows=args.rows, square_m=args.square_m)
    record = calibrate_thermal(
        views,
        spec,
        np.array(stereo["left"]["K"]),
        np.array(stereo["left"]["dist"]),
        invert_thermal=args.invert,
    )
    stereo["thermal"] = record
    save_calibration(stereo, args.out or args.stereo)
    print(
        json.dumps(
            {
                "stereo_rms_px": record["stereo_rms_px"],
                "views_used": record["views_used"],
                "saved": str(args.out or args.stereo),
            },
            indent=2,
        )
    )
    return 0


def _add_flir_overrides(p: argparse.ArgumentParser) -> None:
    """The FLIR parameters a user may override, each refused at the door when not physical."""
    from host.cli_types import finite_float

    p.add_argument("--emissivity", type=finite_float(0.0, 1.0, low_open=True))
    p.add_argument("--distance", dest="object_distance_m", type=finite_float(0.0, 10000.0, unit="m"))
    p.add_argument("--reflected", dest="reflected_temp_c", type=finite_float(-273.15, 3000.0, low_open=True))
    p.add_argument("--air-temp", dest="atmospheric_temp_c", type=finite_float(-100.0, 200.0))
    p.add_argument(
        "--humidity", dest="relative_humidity", type=finite_float(0.0, 100.0), help="0-1 or percent"
    )


def main_thermal(argv: list[str]) -> int:
    from host.cli_types import bounded_int, finite_float

    parser = argparse.ArgumentParser(
        prog="python -m host thermal", description="FLIR decoding, thermal-colour fusion and CWSI"
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("flir", help="decode a FLIR radiometric JPEG to a degC matrix and picture")
    p.add_argument("jpeg")
    p.add_argument("--out", default=None, help="output stem (default: beside the JPEG)")
    _add_flir_overrides(p)
    p.set_defaults(func=_cmd_flir)
    p = sub.add_parser("regions", help="per-object temperatures of FLIR JPEGs over a colour-coded mask")
    p.add_argument("jpegs", nargs="+")
    p.add_argument("--mask", required=True, help="colour-coded mask image (e.g. IRimage's leaves.tif)")
    p.add_argument("--object", action="append", help="NUMBER:B,G,R of an object's mask colour (repeatable)")
    p.add_argument("--params", default=None, help="IRimage parameters.csv with per-image object parameters")
    p.add_argument("--out", required=True, help="CSV to write (a PNG is written beside it)")
    _add_flir_overrides(p)
    p.set_defaults(func=_cmd_regions)
    p = sub.add_parser("run", help="fuse every capture of a recorded gantry run (CWSI cloud, CSV, PNG)")
    p.add_argument("run_dir")
    p.add_argument("--calibration", default=None, help="stereo calibration JSON with a 'thermal' section")
    p.add_argument(
        "--air-temp",
        type=finite_float(-40.0, 60.0),
        default=None,
        help="air temperature if no sensor is recorded",
    )
    p.add_argument("--config", default=None, help="JSON of ThermalConfig options")
    p.set_defaults(func=_cmd_run)
    p = sub.add_parser("timeline", help="CWSI versus time across processed runs")
    p.add_argument("run_dirs", nargs="+")
    p.add_argument("--out", required=True)
    p.set_defaults(func=_cmd_timeline)
    p = sub.add_parser("calibrate", help="thermal intrinsics and thermal-to-left extrinsics from a target")
    p.add_argument("--stereo", required=True, help="stereo calibration JSON (host.calibration)")
    p.add_argument("--left", required=True, help="glob of left images")
    p.add_argument("--thermal", required=True, help="glob of thermal images (float32 degC TIFF/.npy)")
    p.add_argument("--board", default="chessboard", choices=("chessboard", "charuco"))
    p.add_argument("--columns", type=bounded_int(2, 100), default=9)
    p.add_argument("--rows", type=bounded_int(2, 100), default=6)
    p.add_argument("--square-m", type=finite_float(0.0, 1.0, low_open=True), default=0.025)
    p.add_argument("--invert", action="store_true", help="the target's warm squares are the dark ones")
    p.add_argument("--out", default=None, help="where to save (default: update the stereo JSON)")
    p.set_defaults(func=_cmd_calibrate)
    args = parser.parse_args(argv)
    return args.func(args)
