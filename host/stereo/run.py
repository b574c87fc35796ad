"""Stereo of recorded runs and the ``python -m host stereo`` command."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import structlog

from agent.errors import ReconstructionError, StorageError
from host.runs import file_safe
from host.stereo.geometry import stereo_maps
from host.stereo.pipeline import reconstruct_pair, save_stereo_products

log = structlog.get_logger()


def _stereo_pairs(frames: list[dict]) -> list[tuple[dict, dict]]:
    """(left, right) frame metadata sharing a trigger id (and camera, when both streams carry one)."""
    groups: dict[tuple, dict[str, dict]] = {}
    for frame in frames:
        if frame.get("stream") in ("left", "right"):
            groups.setdefault((frame.get("trigger_id"), frame.get("camera")), {})[frame["stream"]] = frame
    pairs = [(g["left"], g["right"]) for g in groups.values() if "left" in g and "right" in g]
    if not pairs:  # left and right published under two camera names
        by_trigger: dict = {}
        for frame in frames:
            if frame.get("stream") in ("left", "right"):
                by_trigger.setdefault(frame.get("trigger_id"), {})[frame["stream"]] = frame
        pairs = [(g["left"], g["right"]) for g in by_trigger.values() if "left" in g and "right" in g]
    return sorted(pairs, key=lambda p: (p[0].get("step", 0), str(p[0].get("trigger_id"))))


def _geometry_from_metadata(left_meta: dict, run_dir: Path) -> dict:
    """How to treat a pair without an explicit calibration: a calibration record carried in the
    metadata or stored beside the run, else the intrinsics plus ``stereo.baseline_m`` of a pair that
    the camera already rectified (simulated rigs, factory-rectified USB binocular cameras)."""
    from host.calibration import load_calibration

    stereo = left_meta.get("stereo") or (left_meta.get("intrinsics") or {}).get("stereo") or {}
    record = left_meta.get("calibration") or stereo.get("calibration")
    if isinstance(record, dict) and "Q" in record:
        return {"calibration": record}
    if isinstance(record, str):
        return {"calibration": load_calibration(run_dir / record)}
    if (run_dir / "calibration.json").exists():
        return {"calibration": load_calibration(run_dir / "calibration.json")}
    intrinsics = left_meta.get("intrinsics") or {}
    if "baseline_m" not in stereo or "fx" not in intrinsics:
        raise ReconstructionError(
            f"stereo: frame {left_meta.get('file')} has no calibration and no intrinsics + stereo.baseline_m"
        )
    if any(abs(float(c)) > 1e-9 for c in intrinsics.get("dist") or []) and not stereo.get("rectified", False):
        log.warning(
            "stereo pair has lens distortion but no calibration; matching it unrectified",
            file=left_meta.get("file"),
        )
    return {
        "focal_px": float(intrinsics["fx"]),
        "baseline_m": float(stereo["baseline_m"]),
        "cx": float(intrinsics.get("cx", (intrinsics.get("width", 1) - 1) / 2)),
        "cy": float(intrinsics.get("cy", (intrinsics.get("height", 1) - 1) / 2)),
    }


def pair_inputs(run: Any, left_meta: dict, right_meta: dict, calibration: Any = None) -> tuple:
    """A recorded pair as the stereo pipeline takes it: both images in OpenCV's BGR order (frames are
    stored RGB) and its geometry (the given calibration, else the one its metadata names)."""
    left, right = run.image(left_meta), run.image(right_meta)
    if left.ndim == 3:
        left, right = cv2.cvtColor(left, cv2.COLOR_RGB2BGR), cv2.cvtColor(right, cv2.COLOR_RGB2BGR)
    geometry = (
        {"calibration": calibration}
        if calibration is not None
        else _geometry_from_metadata(left_meta, run.path)
    )
    return left, right, geometry


def match_range_for(
    left_meta: dict, override: tuple[float, float] | None = None
) -> tuple[float, float] | None:
    """The depth range of interest of a pair: the caller's, else the metadata's ``stereo.depth_range_m``,
    else None (estimated from the images)."""
    if override is not None:
        return tuple(override)
    stereo = left_meta.get("stereo") or (left_meta.get("intrinsics") or {}).get("stereo") or {}
    found = stereo.get("depth_range_m")
    return tuple(found) if found else None


def process_stereo_run(
    run_dir: Path,
    calibration: dict | None = None,
    *,
    match_depth_range_m: tuple[float, float] | None = None,
    depth_range_m: tuple[float, float] | None = None,
) -> dict:
    """Stereo products of every left/right pair of a recorded run, under ``products/``: per pair
    ``stereo_<trigger>.ply`` (coloured cloud of the filled, dense disparity), ``..._raw.ply`` (only
    the checked pixels), ``..._disparity.png`` (rectified left + filled disparity),
    ``..._disparity_raw.png``, ``..._stereo.json``; and ``stereo.json`` listing them."""
    from tqdm import tqdm

    from host.runs import load_run

    run = load_run(run_dir)
    pairs = _stereo_pairs(run.frames)
    if not pairs:
        raise ReconstructionError(f"{run_dir}: no left/right frame pairs to process")
    products_dir = run.products
    summaries = []
    maps_cache: dict = {}
    for left_meta, right_meta in tqdm(pairs, desc="stereo pairs", unit="pair"):
        left, right, geometry = pair_inputs(run, left_meta, right_meta, calibration)
        match_range = match_range_for(left_meta, match_depth_range_m)
        maps = None
        if geometry.get("calibration") is not None:
            key = id(geometry["calibration"])
            if key not in maps_cache:
                maps_cache[key] = stereo_maps(geometry["calibration"])
            maps = maps_cache[key]
        products = reconstruct_pair(
            left,
            right,
            **geometry,
            match_depth_range_m=match_range,
            depth_range_m=depth_range_m or match_range,
            maps=maps,
        )
        stem = f"stereo_{file_safe(left_meta.get('trigger_id', len(summaries)))}"
        summary = save_stereo_products(products, products_dir, stem)
        summary.update(
            left=left_meta.get("file"),
            right=right_meta.get("file"),
            trigger_id=left_meta.get("trigger_id"),
            step=left_meta.get("step"),
        )
        summaries.append(summary)
    index = {"pairs": summaries, "count": len(summaries)}
    (products_dir / "stereo.json").write_text(json.dumps(index, indent=2, default=str))
    log.info("stereo run processed", run=str(run_dir), pairs=len(summaries))
    return index


DESCRIPTION = (
    "Stereo reconstruction: rectify, SGBM both ways, filter, fill, reproject, write a coloured cloud."
)


def _parser() -> argparse.ArgumentParser:
    from host.cli_types import finite_float

    parser = argparse.ArgumentParser(prog="python -m host stereo", description=DESCRIPTION)
    parser.add_argument("run_dir", nargs="?", help="recorded run folder")
    parser.add_argument("--left", help="left image (single-pair mode)")
    parser.add_argument("--right", help="right image (single-pair mode)")
    parser.add_argument("--calibration", help="stereo calibration JSON from 'python -m host calibrate'")
    parser.add_argument(
        "--focal-px",
        type=finite_float(0.0, 1e6, low_open=True),
        help="focal length of an already rectified pair",
    )
    parser.add_argument(
        "--baseline-m",
        type=finite_float(0.0, 100.0, low_open=True),
        help="baseline of an already rectified pair",
    )
    parser.add_argument(
        "--match-depth",
        type=finite_float(0.0, 1e4, low_open=True),
        nargs=2,
        metavar=("NEAR", "FAR"),
        help="depth range of interest in metres (sets the disparity search)",
    )
    parser.add_argument(
        "--depth-cut",
        type=finite_float(0.0, 1e4, low_open=True),
        nargs=2,
        metavar=("NEAR", "FAR"),
        help="keep points in this depth range (m); default: the matched range",
    )
    parser.add_argument("--out", help="output folder in single-pair mode")
    return parser


def _read_pair(args: argparse.Namespace, calibration: dict | None) -> tuple[np.ndarray, np.ndarray]:
    """The --left/--right images, refused with one line when unreadable or not a pair of one size."""
    left, right = cv2.imread(args.left), cv2.imread(args.right)
    if left is None or right is None:
        raise StorageError(f"cannot read {args.left if left is None else args.right}")
    if left.shape != right.shape:  # before any matching: say it plainly
        raise StorageError(
            f"left {args.left} is {left.shape[1]}x{left.shape[0]}, right {args.right} is "
            f"{right.shape[1]}x{right.shape[0]}: a stereo pair has one size"
        )
    if calibration is not None and list(calibration["image_size"]) != [left.shape[1], left.shape[0]]:
        raise StorageError(
            f"the pair is {left.shape[1]}x{left.shape[0]}, the calibration {args.calibration} is for "
            f"{calibration['image_size'][0]}x{calibration['image_size'][1]}"
        )
    return left, right


def main_stereo(argv: list[str]) -> int:
    """``python -m host stereo``: a recorded run (RUN_DIR) or one pair (--left/--right)."""
    parser = _parser()
    args = parser.parse_args(argv)
    calibration = None
    if args.calibration:
        from host.calibration import load_calibration

        calibration = load_calibration(args.calibration)
    match_range = tuple(args.match_depth) if args.match_depth else None
    depth_cut = tuple(args.depth_cut) if args.depth_cut else None
    if args.run_dir:
        index = process_stereo_run(
            Path(args.run_dir), calibration, match_depth_range_m=match_range, depth_range_m=depth_cut
        )
        print(f"{index['count']} stereo pairs -> {Path(args.run_dir) / 'products'}")
        return 0
    if not (args.left and args.right and args.out):
        parser.error("give RUN_DIR, or --left, --right and --out")
    left, right = _read_pair(args, calibration)
    if calibration is None and (args.focal_px is None or args.baseline_m is None):
        parser.error("give --calibration, or --focal-px and --baseline-m of an already rectified pair")
    geometry = (
        {"calibration": calibration}
        if calibration is not None
        else {"focal_px": args.focal_px, "baseline_m": args.baseline_m}
    )
    products = reconstruct_pair(
        left, right, **geometry, match_depth_range_m=match_range, depth_range_m=depth_cut
    )
    summary = save_stereo_products(products, Path(args.out), Path(args.left).stem)
    print(f"{summary['points']} points, raw density {summary['raw_density']:.3f} -> {args.out}")
    return 0
