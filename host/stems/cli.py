"""``python -m host stems RUN_DIR``."""

from __future__ import annotations

import argparse
from pathlib import Path

from host.stems.fit import BAND_LIMITS_M, DEFAULT_BAND_M, checked_band
from host.stems.run import process_stems_run


def main_stems(argv: list[str]) -> int:
    """``python -m host stems RUN_DIR``: stem diameters of a recorded field-stereo run."""
    from host.cli_types import finite_float

    parser = argparse.ArgumentParser(prog="python -m host stems", description=main_stems.__doc__)
    parser.add_argument("run_dir", help="recorded run folder with left/right pairs")
    parser.add_argument("--calibration", help="stereo calibration JSON (else the frames' own geometry)")
    parser.add_argument(
        "--band",
        type=finite_float(*BAND_LIMITS_M, unit="m"),
        nargs=2,
        default=DEFAULT_BAND_M,
        metavar=("LOW", "HIGH"),
        help="measuring band, metres above the ground (default 0.05 0.10)",
    )
    parser.add_argument(
        "--match-depth",
        type=finite_float(0.0, 1e4, low_open=True, unit="m"),
        nargs=2,
        metavar=("NEAR", "FAR"),
        help="depth range of interest in metres (sets the disparity search)",
    )
    args = parser.parse_args(argv)
    try:  # a band the fit cannot use is refused before any pair is matched
        band = checked_band(tuple(args.band))
    except ValueError as exc:
        parser.error(str(exc))
    if args.match_depth and not args.match_depth[0] < args.match_depth[1]:
        parser.error(f"--match-depth {args.match_depth[0]:g} {args.match_depth[1]:g}: want NEAR < FAR")
    calibration = None
    if args.calibration:
        from host.calibration import load_calibration

        calibration = load_calibration(args.calibration)
    summary = process_stems_run(
        Path(args.run_dir),
        calibration,
        band_m=band,
        match_depth_range_m=tuple(args.match_depth) if args.match_depth else None,
    )
    print(
        f"{summary['stems']} stems from {summary['pairs']} pairs: {summary['diameters_mm']} mm"
        f" -> {Path(args.run_dir) / 'products' / 'stems.csv'}"
    )
    return 0
