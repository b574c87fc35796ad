"""``python -m host serve ROOT``: process recorded runs as they land under ROOT, on a Dask cluster.

python -m host serve /data/runs                       # a LocalCluster of 2 workers, SQLite beside the runs
python -m host serve /data/runs --workers 4 --db postgresql://phenorig@db/facility
python -m host serve /data/runs --scheduler tcp://cluster:8786
python -m host serve /data/runs --once --retry-failed  # what is there (failed runs again), then exit
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path

from host.cli_types import bounded_int, finite_float


def scheduler_url(text: str) -> str:
    if not text.startswith(("tcp://", "tls://", "ucx://")) or len(text.split("://", 1)[1]) < 1:
        raise argparse.ArgumentTypeError(f"{text[:60]!r}: expected a scheduler address like tcp://host:8786")
    return text


def runs_root(text: str) -> Path:
    path = Path(text)
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: not a folder (the root the recorder writes runs under)")
    return path


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m host serve", description=__doc__.split("\n")[0])
    p.add_argument("root", type=runs_root, help="folder the runs land under (searched by content)")
    p.add_argument(
        "--db",
        default=None,
        help="catalogue: sqlite:///PATH or postgresql://... (default: ROOT/catalogue.sqlite)",
    )
    p.add_argument("--workers", type=bounded_int(1, 256), default=2, help="LocalCluster worker processes")
    p.add_argument("--scheduler", type=scheduler_url, default=None, help="a running Dask scheduler instead")
    p.add_argument("--once", action="store_true", help="process what is there, then exit")
    p.add_argument(
        "--poll", type=finite_float(0.05, 3600.0), default=2.0, help="seconds between scans of ROOT"
    )
    p.add_argument("--retry-failed", action="store_true", help="queue the runs that failed before again")
    p.add_argument(
        "--timeout",
        type=finite_float(0.0, 30 * 86400.0),
        default=0.0,
        help="with --once: give up after S seconds",
    )
    return p


def main_serve(argv: list[str]) -> int:
    from host.facility.serve import Facility, ServeOptions

    args = _parser().parse_args(argv)
    options = ServeOptions(
        root=args.root,
        db_url=args.db,
        workers=args.workers,
        scheduler=args.scheduler,
        once=args.once,
        poll_s=args.poll,
        retry_failed=args.retry_failed,
        timeout_s=args.timeout,
    )
    facility = Facility(options)
    signal.signal(signal.SIGTERM, lambda *_: facility.stop.set())
    try:
        counts = facility.serve()
    except KeyboardInterrupt:
        counts = facility.catalogue.counts()
    finally:
        facility.close()
    print(json.dumps({"facility": counts}), flush=True)
    return 1 if counts.get("failed") else 0


if __name__ == "__main__":
    sys.exit(main_serve(sys.argv[1:]))
