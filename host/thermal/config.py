"""The thermal fusion's options (``ThermalConfig``): canopy colour rule, registration, CWSI checks.

A pydantic model like the agent's config: unknown keys, NaN/inf, bools for numbers, strings for numbers
and values outside their physical range are refused with one line naming the option (``from_dict``
is the door of ``python -m host thermal run --config``).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, StrictBool, ValidationError, model_validator

from agent.validation import Finite, Int, describe


class ThermalConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, validate_assignment=True)

    # canopy in HSV, OpenCV units (H 0-179, S and V 0-255) as the gantry rig gave them: H 35-100,
    # S lowered for shade and raised for direct sun
    hue: tuple[Int(ge=0, le=179), Int(ge=0, le=179)] = (35, 100)
    sat_min: Int(ge=0, le=255) = 60
    val_min: Int(ge=0, le=255) = 25
    presmooth_sigma: Finite(ge=0.0, le=20.0) = (
        1.0  # Gaussian before sharpening: keeps sub-pixel texture noise out of SIFT
    )
    sharpen: Finite(ge=0.0, le=10.0) = 0.5  # Laplacian sharpening strength
    detector: Literal["sift", "orb"] = "sift"  # "sift" | "orb"
    feature_max_width: Int(ge=32, le=20_000) = 640
    max_features: Int(ge=10, le=1_000_000) = 6000
    ratio: Finite(gt=0.0, le=1.0) = 0.8
    epipolar_tol_px: Finite(gt=0.0, le=100.0) = 1.5
    ransac_px: Finite(gt=0.0, le=100.0) = 3.0  # in left-image pixels
    min_matches: Int(ge=4, le=100_000) = 20
    offset_search_px: Finite(ge=0.0, le=100.0) = 4.0  # half-width of the SSIM offset search, thermal pixels
    offset_coarse_step_px: Finite(gt=0.0, le=100.0) = 1.0
    offset_fine_step_px: Finite(gt=0.0, le=100.0) = 0.25
    ssim_min: Finite(ge=-1.0, le=1.0) = 0.15
    depth_range_m: tuple[Finite(gt=0.0, le=100.0), Finite(gt=0.0, le=100.0)] = (0.3, 3.0)
    occlusion_tolerance_m: Finite(ge=0.0, le=10.0) = (
        0.02  # a point farther than the thermal view's nearest surface + this is hidden
    )
    outlier_neighbours: Int(ge=1, le=1000) = 50
    outlier_std_ratio: Finite(ge=0.0, le=100.0) = 0.5
    kmeans: StrictBool = True
    kmeans_scope: Literal["plant", "canopy"] = "plant"  # "plant" | "canopy"
    kmeans_min_separation_c: Finite(ge=0.0, le=100.0) = 2.0
    kmeans_max_removed: Finite(ge=0.0, le=1.0) = 0.35  # flag when k-means drops more than this share
    # soil mixes into samples at the canopy's edge: on 26 tuning seeds every removed cluster was such a
    # fringe (median 0.3-0.9 thermal px from the edge); a cluster whose median lies deeper is leaves
    kmeans_fringe_max_thermal_px: Finite(ge=0.0, le=1000.0) = 2.0
    min_plant_pixels: Int(ge=0, le=100_000_000) = 200
    dry_offset_c: Finite(gt=0.0, le=50.0) = 7.0
    wet_region_thermal_px: tuple[Int(ge=0), Int(ge=0), Int(ge=0), Int(ge=0)] | None = None  # x0, y0, x1, y1
    wet_window_px: Int(ge=3, le=1001) = 21  # then 2/3, 1/2, 1/3 of it (>= 7 px) if none fits
    wet_max_std_c: Finite(gt=0.0, le=50.0) = 0.35
    wet_min_depression_c: Finite(ge=0.0, le=50.0) = (
        1.0  # a wet surface evaporates: colder than the air by at least this
    )
    max_trigger_skew_ms: Finite(ge=0.0, le=3_600_000.0) = 100.0
    cwsi_clip_warn: Finite(ge=0.0, le=1.0) = 0.25  # flag when more than this share of points is clipped
    # self-checks of a CWSI (``capture_quality``); a failed one makes the capture untrustworthy
    min_canopy_fraction: Finite(ge=0.0, le=1.0) = 0.01  # canopy share of the left image
    max_canopy_fraction: Finite(ge=0.0, le=1.0) = 0.9  # more: the colour rule took the background for canopy
    min_canopy_seen: Finite(ge=0.0, le=1.0) = 0.5  # share of canopy stereo points that got a temperature
    # share of canopy pixels the stereo matched, overall and for the worst plant: the mean over the
    # points is the canopy's only if the points cover it
    min_canopy_coverage: Finite(ge=0.0, le=1.0) = 0.7
    min_plant_coverage: Finite(ge=0.0, le=1.0) = 0.55
    min_reference_span_c: Finite(ge=0.0, le=100.0) = (
        3.0  # T_dry - T_wet: a 0.1 degC error is 0.033 CWSI at 3 degC
    )
    max_below_wet_share: Finite(ge=0.0, le=1.0) = 0.1  # canopy points colder than the wet reference
    ground_tolerance_m: Finite(gt=0.0, le=10.0) = (
        0.015  # stereo points this close to the floor plane are floor
    )
    min_ground_share: Finite(ge=0.0, le=1.0) = 0.2
    min_registration_ssim: Finite(ge=-1.0, le=1.0) = 0.3
    # area means (``host.thermal.area``): strata of this many thermal pixels, cut again by plant
    area_tile_thermal_px: Int(ge=1, le=1000) = 12
    min_canopy_area_measured: Finite(ge=0.0, le=1.0) = 0.85  # area share of plants with a temperature
    min_plant_area_measured: Finite(ge=0.0, le=1.0) = 0.5  # of a plant's area, the share measured directly
    # |area-weighted - plain point mean|: the result rests on filling unseen canopy from its neighbours
    max_area_weighting_shift_cwsi: Finite(ge=0.0, le=1.0) = 0.03
    # samples closer than this to the canopy edge in the thermal image mix leaf with soil
    mixed_pixel_margin_thermal_px: Finite(ge=0.0, le=100.0) = 1.5
    max_mixed_pixel_shift_cwsi: Finite(ge=0.0, le=1.0) = 0.01  # |mean of all - mean away from the edge|
    max_occluded_in_thermal_share: Finite(ge=0.0, le=1.0) = 0.3  # canopy hidden from the thermal camera

    @model_validator(mode="after")
    def _ordered(self) -> ThermalConfig:
        if not self.hue[0] <= self.hue[1]:
            raise ValueError(f"hue: the low bound {self.hue[0]} is above the high {self.hue[1]}")
        if not self.depth_range_m[0] < self.depth_range_m[1]:
            raise ValueError(
                f"depth_range_m: near {self.depth_range_m[0]} m is not before far {self.depth_range_m[1]} m"
            )
        if not self.min_canopy_fraction < self.max_canopy_fraction:
            raise ValueError("min_canopy_fraction must be below max_canopy_fraction")
        region = self.wet_region_thermal_px
        if region is not None and not (region[0] < region[2] and region[1] < region[3]):
            raise ValueError(f"wet_region_thermal_px {region}: x0 < x1 and y0 < y1 expected")
        return self

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> ThermalConfig:
        """Options from JSON-like data; a bad one raises ``ValueError`` naming it, in one line."""
        if data is not None and not isinstance(data, dict):
            raise ValueError(f"thermal options must be a JSON object, not {type(data).__name__}")
        try:
            return cls.model_validate(data or {})
        except ValidationError as exc:
            raise ValueError(f"thermal options: {describe(exc, unknown='unknown thermal option')}") from None
