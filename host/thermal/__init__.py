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
   below air temperature); clipped to [0, 1] with the counts; the canopy mean is an area mean of the
   canopy the colour camera sees (``area``): each point weighted by its footprint (depth^2, not a
   pixel mean that favours the leaves nearest the camera) and scaled to stand for its stratum (a small
   tile of one plant), so a plant that lost points to the thermal view's edge, to occlusion from the
   thermal camera's side or to the filters keeps its share of the canopy.
4. **Self-checks** (``capture_quality``): registration SSIM and offset inside its search, homography
   residual, canopy fraction of the image and the share of it the thermal camera saw, wet-reference
   spread and the dry-wet span, the canopy area measured, how far the area weighting and the samples
   at the canopy edge (mixed leaf and soil pixels) move the mean, the share hidden from the thermal
   camera; ``summary["trustworthy"]`` is false, with ``reasons``, when one fails.

A capture that cannot give a trustworthy figure raises ``ReconstructionError`` (frames of different
triggers, too few features, no wet reference in view); softer doubts go into ``flags``.

The package, by step: ``config`` (ThermalConfig), ``geometry`` (calibrated cameras, depth buffer,
dense grid), ``images`` (colour rules, SSIM), ``registration``, ``cwsi`` (clean-up, wet reference,
checks), ``area`` (area means and their evidence), ``fusion`` (``process_capture``), ``calibration`` (thermal camera), ``products``, ``run``
(recorded runs), ``regions`` (IRimage-style tables), ``cli`` (``python -m host thermal``).
Everything other modules used from the former single module is importable from here.
"""

from host.sampling import sample_bilinear
from host.thermal.calibration import calibrate_thermal, thermal_to_gray
from host.thermal.cli import main_thermal
from host.thermal.config import ThermalConfig
from host.thermal.cwsi import (
    WetReference,
    capture_quality,
    cwsi_values,
    find_wet_reference,
    ground_pixels,
    kmeans_filter,
    kmeans_leaf_groups,
    splat_mask,
    two_means_1d,
)
from host.thermal.fusion import CaptureResult, check_same_trigger, process_capture
from host.thermal.geometry import (
    DenseGrid,
    FusionGeometry,
    dense_grid,
    thermal_depth_buffer,
    visible_in_thermal,
)
from host.thermal.images import canopy_mask, excess_green, sharpen_laplacian, ssim_masked
from host.thermal.products import (
    CSV_COLUMNS,
    plot_cwsi_timeline,
    save_capture_products,
    write_run_csv,
)
from host.thermal.regions import flir_region_table, mask_region_stats, read_irimage_parameters
from host.thermal.registration import Registration, match_left_right, register_capture
from host.thermal.run import geometry_from_sim_metadata, process_thermal_run

__all__ = [
    "CSV_COLUMNS",
    "CaptureResult",
    "DenseGrid",
    "FusionGeometry",
    "Registration",
    "ThermalConfig",
    "WetReference",
    "calibrate_thermal",
    "canopy_mask",
    "capture_quality",
    "check_same_trigger",
    "cwsi_values",
    "dense_grid",
    "excess_green",
    "find_wet_reference",
    "flir_region_table",
    "geometry_from_sim_metadata",
    "ground_pixels",
    "kmeans_filter",
    "kmeans_leaf_groups",
    "main_thermal",
    "mask_region_stats",
    "match_left_right",
    "plot_cwsi_timeline",
    "process_capture",
    "process_thermal_run",
    "read_irimage_parameters",
    "register_capture",
    "sample_bilinear",
    "save_capture_products",
    "sharpen_laplacian",
    "splat_mask",
    "ssim_masked",
    "thermal_depth_buffer",
    "thermal_to_gray",
    "two_means_1d",
    "visible_in_thermal",
    "write_run_csv",
]
