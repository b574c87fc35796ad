"""Stereo reconstruction: rectify, SGBM both ways, filter, fill, reproject, write a coloured cloud.

Steps, as the gantry and field rigs do them:

1. **Rectify** the pair with the calibration's maps (``host.calibration``); frames that a simulated
   or factory-rectified camera publishes (metadata ``stereo.rectified``) are used as they are.
2. **Parameters from the rig**: the depth range of interest and ``f * B`` give the disparity range
   (``d = f B / z``): minDisparity = floor(f B / z_max), numDisparities = the span up to f B / z_min
   rounded up to 16. The block size comes from the image's texture (fraction of pixels with a strong
   gradient): fine texture takes a small block, bland surfaces a larger one.
3. **SGBM** (3-way mode, grey images, P1/P2 = 8/32 x block area) left-to-right and right-to-left
   (the right view is matched as the mirrored problem), then a **left-right consistency check**
   (|d_L(x) - d_R(x - d_L)| <= 1 px), **speckle filtering** (small disconnected disparity islands
   removed) and a **median filter** on the valid pixels, fused on one int16 map (the median is taken
   on its uint16 offsets from the invalid value: the float median's very values at a third of its
   cost). SGBM gives up on
   the first minDisparity + numDisparities columns: a pair with minDisparity > 0 is first shifted by
   it (those columns cannot match anyway), and below 0.5 MP both views are padded on the left by
   numDisparities. Above 0.5 MP the left view is matched at full size *unpadded*; the right view and
   the left edge strip come from the half-size pair (1/8 of the cost each; the check then takes a
   2 px tolerance), with the same bad-pixel rates on the native Middlebury scenes (bench/stereo_bench.py
   prints the upscaled ones too, and each stage's CPU beside the bare SGBM call: at 1280x720 the
   half-size right view costs 0.18 of it, the strip 0.04, rectification, check, filters, filling and
   reprojection ~0.2 together; end to end 1.40-1.50x in CPU seconds on a loaded 2-core machine). This is the "raw"
   disparity: sparse, with the invalid pixels marked. Without a depth range the search is estimated
   from a coarse match of the pair (``estimate_disparity_range``).
4. **Hole filling** by a multi-level mean filter: starting from a large window and halving it down to
   3x3, every invalid pixel takes the mean of the valid disparities in its window, so the finest
   window that sees valid neighbours wins (that window comes from each hole's chessboard distance
   to the nearest valid pixel, one distance transform; its mean from integral images). The result
   is 100 % dense.
5. **Reprojection** (only of the pixels kept; image-sized planes when most are) with the rectified Q to metres in the rectified left camera frame, a depth cut
   (the field rig kept 0.002-0.8 m), a coloured PLY (``host.cloud.write_ply``) and a false-colour
   disparity PNG.
"""

from host.stereo.disparity import (
    DisparityResult,
    compute_disparity,
    fill_disparity_holes,
    left_right_check,
)
from host.stereo.evaluation import MiddleburyScene, evaluate_disparity, load_middlebury_scene, textbook_sgbm
from host.stereo.geometry import disparity_to_points, q_from_rectified, rectify_pair, stereo_maps
from host.stereo.params import (
    DEFAULT_DEPTH_RANGE_M,
    StereoParams,
    disparity_range_for_rig,
    estimate_disparity_range,
    params_for_range,
    params_for_rig,
    texture_block_size,
)
from host.stereo.pipeline import StereoProducts, reconstruct_pair, save_stereo_products
from host.stereo.run import (
    _geometry_from_metadata,
    _stereo_pairs,
    main_stereo,
    match_range_for,
    pair_inputs,
    process_stereo_run,
)

__all__ = [
    "DEFAULT_DEPTH_RANGE_M",
    "DisparityResult",
    "MiddleburyScene",
    "StereoParams",
    "StereoProducts",
    "_geometry_from_metadata",
    "_stereo_pairs",
    "compute_disparity",
    "disparity_range_for_rig",
    "disparity_to_points",
    "estimate_disparity_range",
    "evaluate_disparity",
    "fill_disparity_holes",
    "left_right_check",
    "load_middlebury_scene",
    "main_stereo",
    "match_range_for",
    "pair_inputs",
    "params_for_range",
    "params_for_rig",
    "process_stereo_run",
    "q_from_rectified",
    "reconstruct_pair",
    "rectify_pair",
    "save_stereo_products",
    "stereo_maps",
    "textbook_sgbm",
    "texture_block_size",
]
