"""One pair end to end (rectify, parameters, disparity, points) and its products on disk."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import structlog

from agent.errors import ReconstructionError
from host.cloud import write_ply
from host.stereo.disparity import DisparityResult, compute_disparity
from host.stereo.geometry import disparity_to_points, q_from_rectified, rectify_pair
from host.stereo.params import (
    DEFAULT_DEPTH_RANGE_M,
    StereoParams,
    estimate_disparity_range,
    params_for_range,
    params_for_rig,
)

log = structlog.get_logger()


@dataclass
class StereoProducts:
    params: StereoParams
    result: DisparityResult
    points: np.ndarray
    colors: np.ndarray | None
    pixels: np.ndarray  # (N, 2) row, col of each point in the rectified left image
    rectified_left: np.ndarray
    q: np.ndarray
    timings_s: dict
    depth_range_m: tuple[float, float] = DEFAULT_DEPTH_RANGE_M


def reconstruct_pair(
    left: np.ndarray,
    right: np.ndarray,
    *,
    calibration: dict | None = None,
    focal_px: float | None = None,
    baseline_m: float | None = None,
    cx: float | None = None,
    cy: float | None = None,
    params: StereoParams | None = None,
    match_depth_range_m: tuple[float, float] | None = (0.2, 0.8),
    depth_range_m: tuple[float, float] | None = DEFAULT_DEPTH_RANGE_M,
    use_filled: bool = True,
    maps=None,
) -> StereoProducts:
    """Full stereo of one pair. With a ``calibration`` the pair is rectified first; otherwise it must be
    rectified already and ``focal_px``, ``baseline_m`` (and ``cx``, ``cy``) describe it.
    ``match_depth_range_m`` (the depths of interest) sets the disparity search; None estimates it from
    the pair. ``depth_range_m`` cuts the cloud; None keeps the depths the search covers."""
    timings = {}
    start = time.perf_counter()
    if calibration is not None:
        left, right = rectify_pair(left, right, calibration, maps, grey_right=True)
        q = np.array(calibration["Q"], dtype=np.float64)
        focal_px = float(calibration["P1"][0][0])
        baseline_m = float(calibration["baseline_m"])
    else:
        if focal_px is None or baseline_m is None:
            raise ReconstructionError(
                "stereo: need a calibration, or focal_px and baseline_m of a rectified pair"
            )
        height, width = left.shape[:2]
        q = q_from_rectified(
            focal_px,
            (width - 1) / 2 if cx is None else cx,
            (height - 1) / 2 if cy is None else cy,
            baseline_m,
        )
    timings["rectify_s"] = time.perf_counter() - start
    if params is None:
        if match_depth_range_m is None:
            low, count = estimate_disparity_range(left, right)
            params = params_for_range(left, low, count)
        else:
            params = params_for_rig(left, focal_px, baseline_m, match_depth_range_m)
    if depth_range_m is None:
        focal_baseline = focal_px * baseline_m
        depth_range_m = (
            focal_baseline / (params.max_disparity + 1),
            focal_baseline / max(params.min_disparity, 0.5),
        )
    result = compute_disparity(left, right, params, fill=use_filled)
    timings.update(result.timings_s)
    start = time.perf_counter()
    if use_filled:
        disparity, valid = result.filled, np.ones_like(result.valid)
    else:
        disparity, valid = result.disparity, result.valid
    points, colors, pixels = disparity_to_points(disparity, valid, q, left, depth_range_m)
    timings["reproject_s"] = time.perf_counter() - start
    log.info(
        "stereo pair",
        points=len(points),
        density=round(result.density, 3),
        min_disparity=params.min_disparity,
        num_disparities=params.num_disparities,
        block_size=params.block_size,
        **{k: round(v, 3) for k, v in timings.items()},
    )
    return StereoProducts(params, result, points, colors, pixels, left, q, timings, tuple(depth_range_m))


def save_stereo_products(products: StereoProducts, out_dir: Path, stem: str) -> dict:
    """PLY cloud, disparity PNG (false colour beside the rectified left image) and a JSON summary."""
    from host.pictures import save_disparity_picture

    out_dir.mkdir(parents=True, exist_ok=True)
    ply = write_ply(out_dir / f"{stem}.ply", products.points, products.colors)
    raw_name = None
    if products.result.filled is not None:
        # the checked-only cloud beside the dense one: filled pixels are interpolated, not measured
        raw_points, raw_colors, _ = disparity_to_points(
            products.result.disparity,
            products.result.valid,
            products.q,
            products.rectified_left,
            products.depth_range_m,
        )
        raw_name = write_ply(out_dir / f"{stem}_raw.ply", raw_points, raw_colors).name
    shown = products.result.filled if products.result.filled is not None else products.result.disparity
    png = save_disparity_picture(
        out_dir / f"{stem}_disparity.png", shown, np.isfinite(shown), products.rectified_left
    )
    raw_png = save_disparity_picture(
        out_dir / f"{stem}_disparity_raw.png", products.result.disparity, products.result.valid
    )
    summary = {
        "cloud": ply.name,
        "raw_cloud": raw_name,
        "disparity_png": png.name,
        "raw_disparity_png": raw_png.name,
        "points": len(products.points),
        "raw_density": products.result.density,
        "params": {k: v for k, v in asdict(products.params).items()},
        "timings_s": products.timings_s,
    }
    (out_dir / f"{stem}_stereo.json").write_text(json.dumps(summary, indent=2))
    return summary
