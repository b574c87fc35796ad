"""The thermal fusion's options (``ThermalConfig``): canopy colour rule, registration, CWSI checks."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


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
