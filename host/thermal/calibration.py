"""Thermal intrinsics and the colour -> thermal extrinsics from a target both cameras see."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import structlog

from agent.errors import ReconstructionError

log = structlog.get_logger()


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
