"""``python -m host import BAG_OR_MCAP --out RUNS [--mapping FILE]``: a bag becomes a recorded run."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pydantic import ValidationError

from agent.errors import PhenoRigError


def main_import(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m host import",
        description="turn a ROS 1 bag, a ROS 2 bag (sqlite3 or MCAP) or an MCAP file into a recorded run",
    )
    parser.add_argument("bag", type=Path, help="a .bag file, a ROS 2 bag folder, a .db3 or a .mcap file")
    parser.add_argument(
        "--out", required=True, type=Path, help="runs folder (the run goes to OUT/<rig>/<run_id>)"
    )
    parser.add_argument(
        "--mapping", type=Path, default=None, help="topic mapping TOML (default: common names)"
    )
    parser.add_argument(
        "--run-id", default=None, help="run id (default: the exported run's, or the bag's name)"
    )
    parser.add_argument("--rig", default=None, help="rig id of the run (overrides the mapping's)")
    parser.add_argument(
        "--plan-kind", default=None, help="e.g. burst: a field stereo run for the stems pipeline"
    )
    args = parser.parse_args(argv)
    from host.bags import import_bag, load_mapping

    try:
        mapping = load_mapping(args.mapping)
        updates = {k: v for k, v in (("rig", args.rig), ("plan_kind", args.plan_kind)) if v is not None}
        if updates:
            mapping = type(mapping).model_validate(mapping.model_dump() | updates)
        summary = import_bag(args.bag, args.out, mapping, run_id=args.run_id)
    except PhenoRigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except ValidationError as exc:  # a bad --rig / --plan-kind
        first = exc.errors()[0]
        print(f"error: --{str(first['loc'][0]).replace('_', '-')}: {first['msg']}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    return 0
