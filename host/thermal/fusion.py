"""One capture fused: stereo cloud, registration, temperatures, CWSI (``process_capture``)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import cv2
import numpy as np
import structlog

from agent.errors import ReconstructionError
from host.sampling import sample_bilinear
from host.stage import stage
from host.thermal.area import (
    canopy_area_weights,
    dense_depth_m,
    edge_distance_px,
    stratum_image,
)
from host.thermal.config import ThermalConfig
from host.thermal.cwsi import (
    _min_plant_coverage,
    capture_quality,
    cwsi_values,
    find_wet_reference,
    ground_pixels,
    kmeans_filter,
    kmeans_leaf_groups,
    splat_mask,
)
from host.thermal.geometry import (
    DenseGrid,
    FusionGeometry,
    _grid_points,
    dense_grid,
    thermal_depth_buffer,
    visible_in_thermal,
)
from host.thermal.images import canopy_mask
from host.thermal.registration import Registration, register_capture

log = structlog.get_logger()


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
    config = config or ThermalConfig()
    timings: dict[str, float] = {}
    trigger = check_same_trigger(frames_meta, config.max_trigger_skew_ms) if frames_meta else {}
    _check_sizes(left, right, thermal, geometry)
    with stage("thermal/rectify", timings, key="rectify_s"):
        left_bgr, right_bgr, left_rect, right_rect = _rectify(left, right, geometry)
    with stage("thermal/stereo", timings, key="stereo_s"):
        products = _stereo_cloud(left_bgr, right_bgr, geometry, config)
    with stage("thermal/dense_grid", timings, key="dense_grid_s"):
        canopy, zbuf, dense, depth_m = _canopy_and_grid(left_rect, products, geometry, config)
    with stage("thermal/registration"):
        registration = register_capture(
            left_rect, right_rect, thermal, geometry, config, control_points, dense
        )
    timings.update(registration.timings_s)
    with stage("thermal/sample", timings, key="sample_s"):
        cloud, counts = _sample_temperatures(products, canopy, thermal, registration, geometry, zbuf, config)
    with stage("thermal/outliers", timings, key="outliers_s"):
        cloud = _drop_outliers(cloud, counts, config)
    flags = list(registration.flags)
    with stage("thermal/kmeans", timings, key="kmeans_s"):
        cloud, plant_labels = _kmeans_per_plant(cloud, canopy, geometry, counts, flags, config)
    with stage("thermal/cwsi", timings, key="cwsi_s"):
        wet, t_dry, cwsi, clipped, canopy_in_thermal = _reference_and_cwsi(
            thermal, canopy, cloud, registration, geometry, air_temp_c, counts, flags, config
        )
    _coverage_counts(canopy, products, plant_labels, counts, config)
    weights = _area_evidence(
        cloud, cwsi, canopy, plant_labels[0], depth_m, canopy_in_thermal, geometry, counts, config
    )
    quality, reasons = capture_quality(registration, counts, float(canopy.mean()), wet, t_dry, config)
    summary = _summary(
        trigger,
        cloud,
        cwsi,
        weights,
        clipped,
        counts,
        registration,
        wet,
        t_dry,
        air_temp_c,
        flags,
        quality,
        reasons,
    )
    summary["timings_s"] = {k: round(v, 4) for k, v in timings.items()}
    log.info(
        "thermal capture fused",
        trigger_id=trigger.get("trigger_id"),
        points=len(cloud.points),
        canopy_cwsi=round(summary["canopy_cwsi"], 4),
        t_wet_c=round(wet.temp_c, 2),
        offset_px=[round(v, 2) for v in registration.offset_px],
        ssim=round(registration.ssim, 3),
        flags=len(flags),
    )
    thermal_on_left = cv2.warpPerspective(
        thermal.astype(np.float32),
        registration.homography,
        tuple(geometry.image_size),
        flags=cv2.INTER_LINEAR,
        borderValue=float("nan"),
    )
    return CaptureResult(
        summary=summary,
        points=cloud.points,
        colors=cloud.colors,
        temperature_c=cloud.temps,
        cwsi=cwsi,
        pixels=cloud.pixels,
        thermal_px=cloud.thermal_px,
        registration=registration,
        thermal_on_left=thermal_on_left,
        left_rect=left_rect,
    )


@dataclass
class _CanopyCloud:
    """The canopy's stereo points with what the fusion learnt about each, filtered together."""

    points: np.ndarray
    colors: np.ndarray
    pixels: np.ndarray
    temps: np.ndarray
    thermal_px: np.ndarray
    labels: np.ndarray | None = None  # plant of each point (-1: none)

    def select(self, keep: np.ndarray) -> _CanopyCloud:
        return _CanopyCloud(
            *(a[keep] for a in (self.points, self.colors, self.pixels, self.temps, self.thermal_px)),
            labels=None if self.labels is None else self.labels[keep],
        )


def _check_sizes(left: np.ndarray, right: np.ndarray, thermal: np.ndarray, geometry: FusionGeometry) -> None:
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


def _rectify(left: np.ndarray, right: np.ndarray, geometry: FusionGeometry):
    """(left BGR, right BGR, left RGB, right RGB), rectified (the sim publishes rectified pairs);
    host.stereo wants BGR."""
    left_bgr, right_bgr = cv2.cvtColor(left, cv2.COLOR_RGB2BGR), cv2.cvtColor(right, cv2.COLOR_RGB2BGR)
    if geometry.stereo_calibration is not None:
        from host.stereo import rectify_pair

        left_bgr, right_bgr = rectify_pair(left_bgr, right_bgr, geometry.stereo_calibration)
    left_rect = cv2.cvtColor(left_bgr, cv2.COLOR_BGR2RGB)
    right_rect = cv2.cvtColor(right_bgr, cv2.COLOR_BGR2RGB)
    return left_bgr, right_bgr, left_rect, right_rect


def _stereo_cloud(
    left_bgr: np.ndarray, right_bgr: np.ndarray, geometry: FusionGeometry, config: ThermalConfig
):
    from host.stereo import reconstruct_pair

    return reconstruct_pair(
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


def _canopy_and_grid(
    left_rect: np.ndarray, products, geometry: FusionGeometry, config: ThermalConfig
) -> tuple[np.ndarray, np.ndarray, DenseGrid, np.ndarray]:
    """Canopy mask (colour rule minus the floor plane), the thermal view's depth buffer, the SSIM grid
    and the left view's dense depth (m, NaN where unknown)."""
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
    return canopy, zbuf, dense, dense_depth_m(dense_disparity, geometry.focal_px, geometry.baseline_m)


def _sample_temperatures(
    products,
    canopy: np.ndarray,
    thermal: np.ndarray,
    registration: Registration,
    geometry: FusionGeometry,
    zbuf: np.ndarray,
    config: ThermalConfig,
) -> tuple[_CanopyCloud, dict[str, Any]]:
    """The canopy's stereo points with the temperature where each projects (calibration + refined
    offset), keeping those the thermal camera saw; the counts say how many went where."""
    rows, cols = products.pixels[:, 0], products.pixels[:, 1]
    on_canopy = canopy[rows, cols]
    points = products.points[on_canopy]
    if len(points) < config.min_matches:
        raise ReconstructionError(f"thermal fusion: only {len(points)} stereo points on the canopy")
    pixels = products.pixels[on_canopy]
    thermal_px = geometry.project_to_thermal(points) + np.array(registration.offset_px)
    temps = sample_bilinear(thermal, thermal_px)
    in_view = np.isfinite(temps)
    # a lower leaf the left camera sees but the thermal camera sees through an upper one gets no temperature
    unoccluded = visible_in_thermal(points, zbuf, geometry, config.occlusion_tolerance_m)
    seen = in_view & unoccluded
    counts: dict[str, Any] = {
        "stereo_points": int(len(products.points)),
        "canopy_points": int(len(points)),
        "outside_thermal_view": int((~in_view).sum()),
        "occluded_in_thermal": int((in_view & ~unoccluded).sum()),
        "canopy_seen": int(seen.sum()),
        # every canopy pixel the stereo matched, and where the canopy lies in the thermal image
        # (parallax included), before the thermal side drops any
        "_stereo_canopy_px": pixels,
        "_canopy_splat": thermal_px.copy(),
    }
    cloud = _CanopyCloud(points, products.colors[on_canopy], pixels, temps, thermal_px)
    return cloud.select(seen), counts


def _drop_outliers(cloud: _CanopyCloud, counts: dict[str, Any], config: ThermalConfig) -> _CanopyCloud:
    from host.cloud import statistical_outlier_removal

    keep = statistical_outlier_removal(cloud.points, config.outlier_neighbours, config.outlier_std_ratio)
    counts["outliers_removed"] = int((~keep).sum())
    return cloud.select(keep)


def _kmeans_per_plant(
    cloud: _CanopyCloud,
    canopy: np.ndarray,
    geometry: FusionGeometry,
    counts: dict[str, Any],
    flags: list[str],
    config: ThermalConfig,
) -> tuple[_CanopyCloud, tuple[np.ndarray, np.ndarray]]:
    """Plants = connected canopy regions of the left image; per plant, the k-means temperature filter.
    Returns the cloud (labelled by plant) and (label image, small-region flags) for the coverage check."""
    closed = cv2.morphologyEx(canopy.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((9, 9), np.uint8))
    _, label_image, stats, _ = cv2.connectedComponentsWithStats(closed, connectivity=8)
    labels = label_image[cloud.pixels[:, 0], cloud.pixels[:, 1]]
    small = stats[:, cv2.CC_STAT_AREA] < config.min_plant_pixels
    cloud.labels = np.where(small[labels], -1, labels)
    edge_distance = _canopy_edge_distance_thermal_px(canopy, cloud.pixels, geometry)
    keep = kmeans_filter(cloud.temps, cloud.labels, config, edge_distance)
    removed = int((~keep).sum())
    counts["kmeans_removed"] = removed
    counts["kmeans_leaf_groups"] = kmeans_leaf_groups(cloud.temps, cloud.labels, config, edge_distance)
    if len(cloud.temps) and removed / len(cloud.temps) > config.kmeans_max_removed:
        flags.append(
            f"k-means removed {removed} of {len(cloud.temps)} points ({removed / len(cloud.temps):.0%}): "
            "check registration and the canopy thresholds"
        )
    return cloud.select(keep), (label_image, small)


def _canopy_edge_distance_thermal_px(
    canopy: np.ndarray, pixels: np.ndarray, geometry: FusionGeometry
) -> np.ndarray:
    """Per sample, its distance to the canopy's edge in the left image, in thermal pixels (the left
    image's pixels over the thermal camera's, along x)."""
    inside = np.pad(canopy.astype(np.uint8), 1)  # the image border counts as an edge
    distance = cv2.distanceTransform(inside, cv2.DIST_L2, 5)[1:-1, 1:-1]
    colour_px_per_thermal_px = geometry.image_size[0] / geometry.thermal_size[0]
    return distance[pixels[:, 0], pixels[:, 1]] / colour_px_per_thermal_px


def _reference_and_cwsi(
    thermal: np.ndarray,
    canopy: np.ndarray,
    cloud: _CanopyCloud,
    registration: Registration,
    geometry: FusionGeometry,
    air_temp_c: float,
    counts: dict[str, Any],
    flags: list[str],
    config: ThermalConfig,
):
    """The wet reference (outside the canopy as the thermal camera sees it), T_dry, and CWSI per point.
    Returns (wet, t_dry, cwsi, (clipped low, clipped high), the canopy mask in the thermal image)."""
    tw, th = geometry.thermal_size
    # the canopy in the thermal view: the homography warp of the mask, and (since one homography cannot
    # hold leaves at different heights seen from 12-20 cm away) the canopy points projected in 3D
    warped = cv2.warpPerspective(
        canopy.astype(np.uint8), np.linalg.inv(registration.homography), (tw, th), flags=cv2.INTER_NEAREST
    )
    canopy_in_thermal = (warped > 0) | splat_mask(counts["_canopy_splat"], (tw, th))
    wet = find_wet_reference(thermal, canopy_in_thermal, air_temp_c, config)
    t_dry = air_temp_c + config.dry_offset_c
    if wet.temp_c > air_temp_c - config.wet_min_depression_c:
        flags.append(
            f"wet reference {wet.temp_c:.2f} degC is not below the air {air_temp_c:.2f} degC: "
            "is the reference wet and in the configured region?"
        )
    cwsi, clipped_low, clipped_high = cwsi_values(cloud.temps, wet.temp_c, t_dry)
    counts["below_wet_share"] = clipped_low / max(len(cwsi), 1)
    share_clipped = (clipped_low + clipped_high) / max(len(cwsi), 1)
    if share_clipped > config.cwsi_clip_warn:
        flags.append(f"{share_clipped:.0%} of the CWSI values were clipped to [0, 1]")
    return wet, t_dry, cwsi, (clipped_low, clipped_high), canopy_in_thermal


def _coverage_counts(
    canopy: np.ndarray, products, plant_labels: tuple[np.ndarray, np.ndarray], counts: dict, config
) -> None:
    """Canopy pixels the stereo could match and did, overall and for the worst plant."""
    # the left image's first columns (up to the largest disparity) have no match in the right one:
    # coverage counts only where stereo can exist
    matchable = canopy.copy()
    matchable[:, : int(products.pixels[:, 1].min())] = False
    stereo_canopy_px = counts.pop("_stereo_canopy_px")
    counts["canopy_pixels"] = int(matchable.sum())
    counts["canopy_stereo_pixels"] = int(len(stereo_canopy_px))
    label_image, small = plant_labels
    counts["min_plant_coverage"] = _min_plant_coverage(matchable, label_image, stereo_canopy_px, small)


def _area_evidence(
    cloud: _CanopyCloud,
    cwsi: np.ndarray,
    canopy: np.ndarray,
    label_image: np.ndarray,
    depth_m: np.ndarray,
    canopy_in_thermal: np.ndarray,
    geometry: FusionGeometry,
    counts: dict[str, Any],
    config: ThermalConfig,
) -> np.ndarray:
    """Area weights of the points (``host.thermal.area``) and the figures that say whether the canopy
    mean can stand on them: the canopy area measured, how far the area weighting moved the mean,
    how far the samples near the canopy edge (mixed leaf and soil) move it, the share hidden from the
    thermal camera. Returns the weights; the figures go into ``counts``."""
    tw, th = geometry.thermal_size
    tile_px = int(round(config.area_tile_thermal_px * geometry.image_size[0] / tw))
    strata = stratum_image(canopy, label_image, tile_px)
    area = canopy_area_weights(strata, label_image, depth_m, cloud.pixels, cloud.points[:, 2])
    footprint = np.maximum(cloud.points[:, 2], 1e-3) ** 2
    # the canopy as the thermal camera sees it, closed but not grown (the wet-reference search grows it)
    splat = splat_mask(counts.pop("_canopy_splat"), (tw, th), grow_px=3).astype(np.uint8)
    edge_free = cv2.erode(splat, np.ones((7, 7), np.uint8)) > 0
    distance = edge_distance_px(cloud.thermal_px, edge_free)
    core = distance >= config.mixed_pixel_margin_thermal_px
    if len(cwsi) and area.weights.sum() > 0:
        mean = float(np.average(cwsi, weights=area.weights))
        shift = mean - float(np.average(cwsi, weights=footprint))
        core_mean = float(np.average(cwsi[core], weights=area.weights[core])) if core.any() else math.nan
    else:
        mean = shift = core_mean = math.nan
    counts.update(
        {
            "canopy_area_measured": area.measured_share,
            "min_plant_area_measured": area.min_plant_measured,
            "area_strata": area.strata,
            "area_strata_measured": area.strata_measured,
            "area_weighting_shift_cwsi": shift,
            "edge_point_share": float(1.0 - core.mean()) if len(core) else math.nan,
            "mixed_pixel_shift_cwsi": mean - core_mean,
            "occluded_in_thermal_share": counts["occluded_in_thermal"] / max(counts["canopy_points"], 1),
        }
    )
    return area.weights


def _summary(
    trigger: dict[str, Any],
    cloud: _CanopyCloud,
    cwsi: np.ndarray,
    weights: np.ndarray,
    clipped: tuple[int, int],
    counts: dict[str, Any],
    registration: Registration,
    wet,
    t_dry: float,
    air_temp_c: float,
    flags: list[str],
    quality: dict,
    reasons: list[str],
) -> dict[str, Any]:
    # area means of the canopy the colour camera sees (``host.thermal.area``): each point's footprint
    # (depth^2, not over-weighting the tall leaves nearest the camera), scaled to its stratum's area
    points, temps, labels = cloud.points, cloud.temps, cloud.labels
    area = weights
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
    return {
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
        "cwsi_clipped_low": clipped[0],
        "cwsi_clipped_high": clipped[1],
        "registration": {k: v for k, v in registration.to_dict().items() if k not in ("timings_s",)},
        "plants": plants,
        "flags": flags,
        "ok": not flags,
        "quality": quality,
        "trustworthy": not flags and not reasons,
        "reasons": flags + reasons,
    }
