"""The facility at work: simulated gantry runs from 4 rigs processed by ``host serve`` on a Dask
LocalCluster, against ``host process`` one run after another in the same session.

    PYTHONPATH=. python bench/facility_bench.py [--runs 40] [--throughput-runs 8] [--db postgresql://...]

Prints (1) runs/hour serially (host.process.process_run in this process, one run after another), with
1 and with 2 serve workers, as ratios to the serial rate, on the same kind of runs (fresh copies, so
nothing is cached); (2) the acceptance run: ``--runs`` runs from 4 rigs by serve with 2 workers while one
worker is SIGKILLed mid-task: every run in the catalogue exactly once, no staging left, and the growth /
CWSI plot of a plant seen in 5 runs. Scenes are randomised per seed (never tuned on); the machine's
load is printed too: the ratios only mean something on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

HOUR_NS = 3600 * 10**9
T0 = 1_765_000_000 * 10**9
RIGS = ("gantry-a1", "gantry-a2", "gantry-b1", "gantry-b2")


def make_runs(root: Path, count: int, seed0: int, size: dict) -> list[Path]:
    """``count`` one-position gantry runs spread over the 4 rigs; plant k of 8 is seen every 8th run."""
    from host.facility.simulate import write_gantry_run

    runs = []
    for n in range(count):
        rig = RIGS[n % len(RIGS)]
        plant = f"plant-{n % 8:02d}"
        runs.append(
            write_gantry_run(
                root, rig, f"run-{n:03d}", seed=seed0 + n, started_ns=T0 + n * HOUR_NS, plants=[plant], **size
            )
        )
    return runs


def serial_rate(runs: list[Path]) -> float:
    from host.process import process_run

    start = time.perf_counter()
    for run in runs:
        process_run(run)
    return len(runs) / (time.perf_counter() - start) * 3600.0


def serve(root: Path, workers: int, db: str | None, kill_after: int | None = None) -> dict:
    """Runs/hour of serve on ``root`` (cluster start not counted) and what the kill thread did."""
    from distributed import Client

    from host.facility import Facility, ServeOptions
    from host.facility.serve import local_cluster

    cluster = local_cluster(workers, logging.ERROR)
    client = Client(cluster, timeout=120)
    client.run(lambda: __import__("host.thermal"))  # workers warm, as a serving facility's are
    facility = Facility(
        ServeOptions(root=root, db_url=db, once=True, poll_s=0.2, progress=open(os.devnull, "w")),
        client=client,
    )
    killed: list[int] = []
    if kill_after is not None:
        threading.Thread(target=_killer, args=(facility, client, kill_after, killed), daemon=True).start()
    start = time.perf_counter()
    try:
        counts = facility.serve()
    finally:
        facility.close()
        cluster.close()
    seconds = time.perf_counter() - start
    return {"counts": counts, "seconds": seconds, "rate": counts["done"] / seconds * 3600.0, "killed": killed}


def _killer(facility, client, after: int, killed: list[int]) -> None:
    """SIGKILL the worker running a pipeline once ``after`` runs are done (mid-run, mid-task)."""
    end = time.monotonic() + 1800
    while time.monotonic() < end:
        if _done_runs(Path(facility.root)) >= after:
            pids = client.run(os.getpid)
            for worker, keys in client.processing().items():
                if any(str(k).startswith("pipeline-") for k in keys) and worker in pids:
                    os.kill(pids[worker], signal.SIGKILL)
                    killed.append(pids[worker])
                    return
        time.sleep(0.05)


def _done_runs(root: Path) -> int:
    try:  # products are renamed into place while this looks
        return sum(1 for _ in root.glob("*/*/products/facility_summary.json"))
    except OSError:
        return 0


def check_catalogue(root: Path, db: str | None, expected: int) -> dict:
    from host.catalogue import default_db_url, open_catalogue
    from host.catalogue.plot import plot_plants

    with open_catalogue(db or default_db_url(root)) as cat:
        rows = cat.traits()
        runs = cat.runs()
        keys = [(r["rig"], r["run_id"], r["pipeline"], r["item"], r["trait"]) for r in rows]
        per_run = {(r["rig"], r["run_id"]) for r in rows}
        plant = [r for r in rows if r["plant_id"] == "plant-00" and r["trait"] == "canopy_cwsi"]
        plots = plot_plants([r for r in rows if r["plant_id"] == "plant-00"], root / "plots")
        return {
            "runs_done": sum(r["state"] == "done" for r in runs),
            "runs_in_catalogue_once": len(per_run) == expected and len(runs) == expected,
            "duplicate_rows": len(keys) - len(set(keys)),
            "rows": len(rows),
            "trustworthy_share": round(sum(r["trustworthy"] for r in rows) / max(len(rows), 1), 3),
            "staging_left": len(list(root.rglob(".facility-*"))),
            "plant-00_runs": len({r["run_id"] for r in plant}),
            "plot": [str(p) for p in plots],
        }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs", type=int, default=40)
    p.add_argument("--throughput-runs", type=int, default=8)
    p.add_argument("--db", default=None, help="catalogue URL (default: SQLite beside the runs)")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--out", type=Path, default=None, help="keep the runs here (default: a temp folder)")
    args = p.parse_args()
    size = {"width": args.width, "height": args.width * 9 // 16, "fx": args.width * 0.78}
    base = args.out or Path(tempfile.mkdtemp(prefix="facility-bench-"))
    print(f"load average before: {os.getloadavg()}; {os.cpu_count()} cores")
    figures: dict = {}
    n = args.throughput_runs
    serial = serial_rate(make_runs(base / "serial", n, 1000, size))
    print(f"serial host process: {serial:.0f} runs/h ({n} runs)")
    for workers in (1, 2):
        root = base / f"serve{workers}"
        make_runs(root, n, 1000, size)
        r = serve(root, workers, None)
        figures[f"serve_{workers}"] = r
        print(
            f"serve, {workers} worker(s): {r['rate']:.0f} runs/h = {r['rate'] / serial:.2f}x serial ({r['counts']})"
        )
    accept = base / "acceptance"
    make_runs(accept, args.runs, 2000, size)
    db = args.db
    r = serve(accept, 2, db, kill_after=max(1, args.runs // 4))
    check = check_catalogue(accept, db, args.runs)
    print(
        f"acceptance: {args.runs} runs from {len(RIGS)} rigs, 2 workers, worker pid {r['killed']} SIGKILLed mid-run"
    )
    print(f"  {r['rate']:.0f} runs/h, {r['counts']}")
    print("  " + json.dumps(check))
    print(f"load average after: {os.getloadavg()}")
    ok = (
        check["runs_in_catalogue_once"]
        and not check["duplicate_rows"]
        and not check["staging_left"]
        and r["killed"]
    )
    if args.out is None:
        shutil.rmtree(base / "serial", ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
