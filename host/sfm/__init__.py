"""Structure from motion for turntable and ring captures, on CPU, with pycolmap 4.2.

The pipeline is COLMAP's (SIFT extraction with masks, exhaustive or ring matching, incremental
mapping), tuned for object captures where the intrinsics are known:

- the intrinsics are written into the database as a PINHOLE camera and kept fixed (on a turntable
  self-calibration is poorly constrained: focal length trades against distance to the object);
- features use affine-shape estimation (better matches across the wide baselines of a sparse ring);
- after mapping a final bundle adjustment with a Cauchy loss down-weights the few bad tracks that
  incremental mapping keeps; on the Middlebury temple ring this halves the camera-centre error;
- when the camera centres are known (turntable angles + the camera's pose at angle 0), the model is
  similarity-aligned to them, which puts it in metres and in the turntable frame, and the residual of
  that fit is a check on the whole reconstruction.

Import order matters: cv2 is imported before pycolmap (pycolmap first breaks later zlib compression).
"""

from __future__ import annotations

import cv2  # noqa: F401  (must be imported before pycolmap, see above)

from host.sfm.checks import assess_sfm, check_image_sizes, focal_consistency, image_size
from host.sfm.cli import main_sfm, plot_sfm, save_sfm_products
from host.sfm.colmap import ring_pairs
from host.sfm.geometry import (
    camera_centre,
    centre_errors,
    load_middlebury_cameras,
    similarity_fit,
    turntable_cam_from_table,
)
from host.sfm.model import Intrinsics, SfmOptions, SfmResult, Similarity
from host.sfm.pipeline import run_sfm

__all__ = [
    "Intrinsics",
    "SfmOptions",
    "Similarity",
    "SfmResult",
    "assess_sfm",
    "camera_centre",
    "centre_errors",
    "check_image_sizes",
    "focal_consistency",
    "image_size",
    "load_middlebury_cameras",
    "main_sfm",
    "plot_sfm",
    "ring_pairs",
    "run_sfm",
    "save_sfm_products",
    "similarity_fit",
    "turntable_cam_from_table",
]
