"""``python -m host export RUN [--mcap FILE] [--rerun FILE.rrd] [--files DIR]``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from agent.errors import PhenoRigError


def main_export(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m host export",
        description="write a recorded run (frames, poses, intrinsics, events, products) for other tools",
    )
    parser.add_argument("run_dir", type=Path, help="recorded run folder")
    parser.add_argument("--mcap", type=Path, help="MCAP file of ROS 2 messages (Foxglove opens it as is)")
    parser.add_argument(
        "--rerun", type=Path, help="Rerun recording (.rrd): posed cameras, clouds, meshes, traits"
    )
    parser.add_argument(
        "--files", type=Path, help="folder of plain files: PLY, GLB, CSV, Parquet, cameras.json"
    )
    args = parser.parse_args(argv)
    if not (args.mcap or args.rerun or args.files):
        parser.error("give at least one of --mcap, --rerun, --files")
    if args.rerun and args.rerun.suffix != ".rrd":
        parser.error("--rerun FILE must end in .rrd")
    summary: dict = {"run": str(args.run_dir)}
    try:
        if args.mcap:
            from host.export.mcap_out import export_mcap

            summary["mcap"] = export_mcap(args.run_dir, args.mcap)
        if args.rerun:
            from host.export.rerun_out import export_rerun

            summary["rerun"] = export_rerun(args.run_dir, args.rerun)
        if args.files:
            from host.export.files import export_files

            summary["files"] = export_files(args.run_dir, args.files)
    except PhenoRigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2, default=str))
    return 0
