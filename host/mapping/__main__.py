"""``python -m host mapping FOLDER [--out DIR] [--fps 15] [--intrinsics FILE] [--voxel-m 0.005] [--no-cross-pass]``: the UGV
mapping pipeline on a plain folder (``color/*.png``, 16-bit ``depth/*.png`` in mm, ``intrinsic.json``;
optional ``timestamps.txt`` and ``imu.csv``). Products go to FOLDER/products/mapping (or ``--out``).
Errors reach the host CLI's one error boundary (``error: mapping: why``, exit 2)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from host.cli_types import existing_dir, existing_file, finite_float


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m host mapping", description=__doc__)
    parser.add_argument("folder", type=existing_dir)
    parser.add_argument("--out", type=Path, default=None, help="products folder")
    parser.add_argument("--fps", type=finite_float(0, 1000, low_open=True), default=15.0,
                        help="frame rate when there is no timestamps.txt (default 15)")  # fmt: skip
    parser.add_argument(
        "--intrinsics", type=existing_file, default=None, help="intrinsics JSON (ours or Open3D's)"
    )
    parser.add_argument("--voxel-m", type=finite_float(0.002, 0.05), default=0.005, help="TSDF voxel (m)")
    parser.add_argument("--no-cross-pass", action="store_true",
                        help="do not tie the two passes along the row by the stems both saw (host.mapping.cross_pass)")  # fmt: skip
    args = parser.parse_args(argv)
    from host.mapping import MappingOptions, process_folder
    from host.mapping.cross_pass import CrossPassOptions

    options = MappingOptions(
        voxel_m=args.voxel_m, cross_pass=CrossPassOptions(enabled=not args.no_cross_pass)
    )
    summary = process_folder(args.folder, args.out, args.fps, args.intrinsics, options)
    speed = summary["speed"]
    print(
        f"{summary['frames']} frames, {summary['keyframes']} keyframes; {summary['plant_count']} plants, "
        f"{summary['fruit_count']} fruit ({summary['fruit_trustworthy_count']} trustworthy); OctoMap "
        f"{100 * summary['octomap']['memory_ratio_to_dense']:.1f} % of the dense cloud; "
        f"{speed['realtime_ratio']:.2f}x real time; trustworthy: {summary['trustworthy']}"
        + (f" ({'; '.join(summary['reasons'])})" if summary["reasons"] else "")
    )
    print(f"products in {Path(summary['files']['summary']).parent}")
    return 0


if __name__ == "__main__":
    from host.__main__ import main as host_main

    sys.exit(host_main(["mapping", *sys.argv[1:]]))
