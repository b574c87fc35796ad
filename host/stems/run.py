"""A recorded field-stereo run measured pair by pair (``process_stems_run``), with the simulated truth."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import structlog

from agent.errors import ReconstructionError
from agent.fsutil import atomic_write
from host.runs import file_safe
from host.stems.cloud import StemScan, measure_stems_in_cloud, save_stem_products, write_stems_csv
from host.stems.fit import DEFAULT_BAND_M, checked_band

log = structlog.get_logger()


def _save_class_overlay(path: Path, left_bgr: np.ndarray, pixels: np.ndarray, scan: StemScan) -> Path:
    """The left image with what the geometry found tinted: ground blue, trustworthy stems red, stems
    that failed a check (or the fit) orange."""
    overlay = left_bgr.copy()
    labels = scan.point_labels if scan.point_labels is not None else np.full(len(pixels), -2)
    untrusted = {int(f.label.removeprefix("stem")) for f in scan.fits if not f.trustworthy}
    untrusted |= {int(f["label"].removeprefix("stem")) for f in scan.failures}
    rows, cols = pixels[:, 0], pixels[:, 1]
    overlay[rows[labels == -1], cols[labels == -1]] = (255, 0, 0)
    stem = labels >= 0
    bad = stem & np.isin(labels, sorted(untrusted))
    overlay[rows[stem & ~bad], cols[stem & ~bad]] = (0, 0, 255)
    overlay[rows[bad], cols[bad]] = (0, 165, 255)
    cv2.imwrite(str(path), cv2.addWeighted(left_bgr, 0.5, overlay, 0.5, 0))
    return path


def process_stems_run(
    run_dir: Path,
    calibration: dict | None = None,
    *,
    band_m: tuple[float, float] = DEFAULT_BAND_M,
    match_depth_range_m: tuple[float, float] | None = None,
) -> dict:
    """Stem diameters of every left/right pair of a recorded run: stereo (checked, unfilled disparity:
    filled pixels are guesses and have no place in a diameter), then ``measure_stems_in_cloud``.
    Writes ``products/stems.csv`` (one row per stem and pair), ``stems_<trigger>_<stem>_section.png``,
    ``stems_<trigger>_classes.png`` (ground and stems found on the left image) and ``stems.json``.
    A stem that fails its fit or a self-check is listed with ``trustworthy: false`` and the reason."""
    from tqdm import tqdm

    from host.runs import load_run
    from host.stereo import _stereo_pairs, match_range_for, pair_inputs, reconstruct_pair

    band_m = checked_band(band_m)
    run = load_run(run_dir)
    pairs = _stereo_pairs(run.frames)
    if not pairs:
        raise ReconstructionError(f"{run_dir}: no left/right frame pairs to measure stems in")
    products = run.products
    rows, failures = [], []
    for left_meta, right_meta in tqdm(pairs, desc="stem pairs", unit="pair"):
        left, right, geometry = pair_inputs(run, left_meta, right_meta, calibration)
        stereo = reconstruct_pair(
            left,
            right,
            **geometry,
            use_filled=False,
            match_depth_range_m=match_range_for(left_meta, match_depth_range_m),
            depth_range_m=None,
        )
        trigger = left_meta.get("trigger_id", len(rows))
        try:
            scan = measure_stems_in_cloud(stereo.points, stereo.colors, band_m)
        except ReconstructionError as exc:
            failures.append({"trigger_id": trigger, "reason": str(exc)})
            log.warning("no stems measured", trigger_id=trigger, reason=str(exc))
            continue
        name = f"stems_{file_safe(trigger)}"
        _save_class_overlay(products / f"{name}_classes.png", stereo.rectified_left, stereo.pixels, scan)
        new_rows = save_stem_products(
            scan,
            products,
            name,
            {"trigger_id": trigger, "step": left_meta.get("step"), "left": left_meta.get("file")},
        )
        _add_truth(new_rows, scan, left_meta)
        rows += new_rows
        failures += [{"trigger_id": trigger, **f} for f in scan.failures]
    csv_path = write_stems_csv(products / "stems.csv", rows)
    summary = {
        "stems_csv": csv_path.name,
        "stems": len(rows),
        "pairs": len(pairs),
        "band_m": list(band_m),
        "failures": failures,
        "diameters_mm": [round(r["diameter_m"] * 1000, 2) for r in rows],
        "untrustworthy": sum(1 for r in rows if not r["trustworthy"]),
        "trustworthy": bool(rows) and not failures and all(r["trustworthy"] for r in rows),
    }
    errors = [r["truth_error_m"] for r in rows if r.get("truth_error_m") is not None]
    if any("truth_diameter_m" in r for r in rows):  # simulated runs carry the stems' true diameters
        summary["truth_check"] = {
            "matched": len(errors),
            "unmatched": sum(1 for r in rows if r.get("truth_diameter_m") is None),
            "mae_mm": round(1000 * float(np.mean(np.abs(errors))), 3) if errors else None,
            "rmse_mm": round(1000 * float(np.sqrt(np.mean(np.square(errors)))), 3) if errors else None,
        }
    atomic_write(products / "stems.json", json.dumps(summary, indent=2, default=str))
    log.info("stems run processed", run=str(run_dir), stems=len(rows), pairs=len(pairs))
    return summary


def _add_truth(rows: list[dict], scan: Any, left_meta: dict) -> None:
    """On simulated frames: each fitted stem's true diameter and the error (rows gain two columns)."""
    truth = (left_meta.get("ground_truth") or {}).get("stems")
    pose = (left_meta.get("camera_pose") or {}).get("world_to_cam")
    if not truth or pose is None:
        return
    matches = match_to_truth([f.centre_m for f in scan.fits], truth, np.asarray(pose, dtype=float))
    for row, fit, match in zip(rows, scan.fits, matches, strict=True):
        row["truth_diameter_m"] = None if match is None else match["diameter_m"]
        row["truth_error_m"] = None if match is None else fit.diameter_m - match["diameter_m"]


def axis_distance_m(centre_m, stem: dict, world_to_cam: np.ndarray) -> float:
    """Distance (m) from a point in the camera frame to a truth stem's axis."""
    rotation, translation = world_to_cam[:3, :3], world_to_cam[:3, 3]
    point = rotation @ np.asarray(stem["axis_point_m"]) + translation
    direction = rotation @ np.asarray(stem["axis_direction"])
    return float(np.linalg.norm(np.cross(np.asarray(centre_m) - point, direction)))


def match_to_truth(
    centres_m: list,
    truth_stems: list[dict],
    world_to_cam: np.ndarray,
    max_distance_m: float = 0.01,
    radii_m: list[float] | None = None,
) -> list[dict | None]:
    """For each fitted axis point (camera frame) the truth stem whose axis passes nearest (or None):
    within ``max_distance_m``, or, given the fitted ``radii_m``, wherever the fitted circle overlaps
    the true stem's section (a bad fit's centre can sit a few mm further off than the match radius)."""
    matches = []
    for number, centre in enumerate(centres_m):
        best, best_margin = None, 0.0
        for stem in truth_stems:
            reach = max_distance_m
            if radii_m is not None:
                reach = max(reach, radii_m[number] + stem["diameter_m"] / 2)
            margin = reach - axis_distance_m(centre, stem, world_to_cam)
            if margin > best_margin:
                best, best_margin = stem, margin
        matches.append(best)
    return matches
