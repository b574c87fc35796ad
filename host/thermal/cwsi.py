"""Temperature cloud clean-up, the wet reference, CWSI and the capture's self-checks."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from agent.errors import ReconstructionError
from host.thermal.config import ThermalConfig
from host.thermal.registration import Registration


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


def kmeans_filter(
    temperatures: np.ndarray,
    groups: np.ndarray,
    config: ThermalConfig,
    edge_distance_px: np.ndarray | None = None,
) -> np.ndarray:
    """Keep-mask: within each group, drop the smaller of two temperature clusters when they are at
    least ``kmeans_min_separation_c`` apart (soil seen through or beside leaves).

    Soil mixes into a sample only within about a thermal pixel of the canopy's edge, so with
    ``edge_distance_px`` (per sample, thermal pixels to the nearest non-canopy pixel) a minority lying
    deeper than ``kmeans_fringe_max_thermal_px`` (median) is leaves, not soil: two plants the image
    joined into one region, or a leaf drier than its neighbours. Such a group is split into its two
    clusters and each is filtered on its own."""
    keep = np.ones(len(temperatures), bool)
    if not config.kmeans:
        return keep
    if edge_distance_px is not None:
        edge_distance_px = np.asarray(edge_distance_px, float)
        if edge_distance_px.shape != (len(temperatures),) or not np.isfinite(edge_distance_px).all():
            raise ValueError("kmeans_filter: edge_distance_px needs one finite distance per temperature")
    scope = groups if config.kmeans_scope == "plant" else np.zeros(len(temperatures), int)
    for group in np.unique(scope):
        if group < 0:
            continue
        index = np.nonzero(scope == group)[0]
        _filter_group(temperatures, index, edge_distance_px, config, keep, splits_left=1)
    return keep


def kmeans_leaf_groups(
    temperatures: np.ndarray, groups: np.ndarray, config: ThermalConfig, edge_distance_px: np.ndarray
) -> int:
    """How many groups hold a second body of leaves (a minority cluster away from the canopy's edge)
    that ``kmeans_filter`` kept rather than removed as soil."""
    scope = groups if config.kmeans_scope == "plant" else np.zeros(len(temperatures), int)
    found = 0
    for group in np.unique(scope[scope >= 0]):
        index = np.nonzero(scope == group)[0]
        minority = _minority(temperatures, index, config)
        if minority is not None and _is_leaf_body(edge_distance_px, minority, config):
            found += 1
    return found


def _minority(temperatures: np.ndarray, index: np.ndarray, config: ThermalConfig) -> np.ndarray | None:
    """The smaller of the group's two temperature clusters, or None when they are not apart."""
    if len(index) < 10:
        return None
    labels, low, high = two_means_1d(temperatures[index])
    if not high - low >= config.kmeans_min_separation_c:
        return None
    minority = 0 if (labels == 0).sum() < (labels == 1).sum() else 1
    return index[labels == minority]


def _is_leaf_body(edge_distance_px: np.ndarray | None, minority: np.ndarray, config: ThermalConfig) -> bool:
    return edge_distance_px is not None and float(np.median(edge_distance_px[minority])) > (
        config.kmeans_fringe_max_thermal_px
    )


def _filter_group(
    temperatures: np.ndarray,
    index: np.ndarray,
    edge_distance_px: np.ndarray | None,
    config: ThermalConfig,
    keep: np.ndarray,
    splits_left: int,
) -> None:
    minority = _minority(temperatures, index, config)
    if minority is None:
        return
    if not _is_leaf_body(edge_distance_px, minority, config):
        keep[minority] = False
        return
    if splits_left > 0:  # two bodies of leaves: each may still carry its own soil fringe
        for part in (minority, np.setdiff1d(index, minority, assume_unique=True)):
            _filter_group(temperatures, part, edge_distance_px, config, keep, splits_left - 1)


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
    # a reference partly covered by a leaf leaves no window of the configured size beside the canopy:
    # smaller windows (down to a third of it, never under 7 px) still give a median over 49+ pixels
    win = config.wet_window_px
    windows = [win] + [w for w in (win * 2 // 3 | 1, win // 2 | 1, win // 3 | 1) if 7 <= w < win]
    for size in dict.fromkeys(windows):
        found = _coldest_uniform_window(thermal, canopy_in_thermal, air_temp_c, config, size)
        if found is not None:
            return found
    raise ReconstructionError(
        f"CWSI: no wet reference in view (no uniform non-canopy patch of {windows[-1]}x{windows[-1]} px "
        f"or more colder than the air {air_temp_c:.1f} degC - {config.wet_min_depression_c} degC); "
        "configure wet_region_thermal_px or bring the reference into the thermal view"
    )


def _coldest_uniform_window(
    thermal: np.ndarray, canopy_in_thermal: np.ndarray, air_temp_c: float, config: ThermalConfig, win: int
) -> WetReference | None:
    """The coldest ``win`` x ``win`` window that is uniform, not canopy, wholly inside the image and
    colder than the air, or None."""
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
        return None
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
    and the references (wet patch spread, dry-wet span), and the evidence under the area mean (canopy
    area measured, area-weighting and mixed-pixel shifts, share hidden from the thermal camera).
    Returns ({check: value, limit, passed}, reasons)."""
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
        # the canopy mean is an area mean of the canopy the colour camera sees (``host.thermal.area``):
        # enough of it measured, not resting on filling unseen parts in, not moved by mixed edge pixels,
        # not mostly hidden from the thermal camera's side
        "canopy_area_measured": (counts["canopy_area_measured"], config.min_canopy_area_measured, "min"),
        "min_plant_area_measured": (
            counts["min_plant_area_measured"],
            config.min_plant_area_measured,
            "min",
        ),
        "area_weighting_shift_cwsi": (
            abs(counts["area_weighting_shift_cwsi"]),
            config.max_area_weighting_shift_cwsi,
            "max",
        ),
        "mixed_pixel_shift_cwsi": (
            abs(counts["mixed_pixel_shift_cwsi"]),
            config.max_mixed_pixel_shift_cwsi,
            "max",
        ),
        "occluded_in_thermal_share": (
            counts["occluded_in_thermal_share"],
            config.max_occluded_in_thermal_share,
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
