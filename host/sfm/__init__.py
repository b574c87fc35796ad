"""Structure from motion for turntable and ring captures, on CPU, with pycolmap 4.2.

The pipeline is COLMAP's (SIFT extraction with masks, exhaustive or ring matching, incremental
mapping), tuned for object captures where the intrinsics are known:

- the intrinsics are written into the database as a PINHOLE camera and kept fixed (on a turntable
  self-calibration is poorly constrained: focal length trades against distance to the object);
- pairs are matched by the views' known angles when there are some (up to 70 deg apart, the loop
  closed, each view with at least its two nearest), else exhaustively (or as a ring in name order);
- plain SIFT features (affine-shape estimation is an option: 1.4x the extraction time for little gain);
- after mapping a final bundle adjustment with a Cauchy loss down-weights the few bad tracks that
  incremental mapping keeps; on the Middlebury temple ring this halves the camera-centre error;
- when the camera centres are known (turntable angles + the camera's pose at angle 0), the model is
  similarity-aligned to them, which puts it in metres and in the turntable frame, and the residual of
  that fit is a check on the whole reconstruction;
- with ``SfmOptions.triangulate_known_poses`` and known poses there is no free mapping at all: the
  matches are triangulated with the cameras held (host.sfm.known_poses; posed turntable plants);
- ``SfmOptions.normalise_contrast`` stretches each view's grey levels inside its mask before SIFT
  (dim scenes lose their texture's features to SIFT's absolute DoG threshold).

Import order matters: cv2 is imported before pycolmap (pycolmap first breaks later zlib compression).
"""

from __future__ import annotations

import cv2  # noqa: F401  (must be imported before pycolmap, see above)

from host.sfm.checks import assess_sfm, check_image_sizes, focal_consistency, image_size
from host.sfm.cli import main_sfm, plot_sfm, save_sfm_products
from host.sfm.colmap import angle_pairs, ring_pairs
from host.sfm.geometry import (
    camera_centre,
    centre_errors,
    load_middlebury_angles,
    load_middlebury_cameras,
    similarity_fit,
    turntable_cam_from_table,
)
from host.sfm.model import Intrinsics, SfmOptions, SfmResult, Similarity
from host.sfm.pipeline import run_sfm

__all__ = [
    "Intrinsics",
    "angle_pairs",
    "SfmOptions",
    "Similarity",
    "SfmResult",
    "assess_sfm",
    "camera_centre",
    "centre_errors",
    "check_image_sizes",
    "focal_consistency",
    "image_size",
    "load_middlebury_angles",
    "load_middlebury_cameras",
    "main_sfm",
    "plot_sfm",
    "ring_pairs",
    "run_sfm",
    "save_sfm_products",
    "similarity_fit",
    "turntable_cam_from_table",
]
