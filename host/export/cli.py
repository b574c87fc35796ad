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
    parser.add_argument(
        "--rerun-connect",
        metavar="URL",
        help="stream the run to a running Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    args = parser.parse_args(argv)
    if not (args.mcap or args.rerun or args.files or args.rerun_connect):
        parser.error("give at least one of --mcap, --rerun, --rerun-connect, --files")
    if args.rerun_connect and not args.rerun_connect.startswith(("rerun+http://", "rerun+https://")):
        parser.error("--rerun-connect URL must start with rerun+http:// or rerun+https://")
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
        if args.rerun_connect:
            from host.export.rerun_out import send_to_viewer

            summary["rerun_connect"] = send_to_viewer(args.run_dir, args.rerun_connect)
        if args.files:
            from host.export.files import export_files

            summary["files"] = export_files(args.run_dir, args.files)
    except PhenoRigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2, default=str))
    return 0
