"""The facility at work: simulated gantry runs from 4 rigs processed by ``host serve`` on a Dask
LocalCluster, against ``host process`` one run after another in the same session.

    PYTHONPATH=. python bench/facility_bench.py [--runs 40] [--throughput-runs 8] [--rounds 3] [--db ...]

Prints (1) runs/hour serially as a user runs it (``python -m host process RUN``, a new process per run)
and in one warm process (host.process.process_run one run after another), and with 1 and 2 serve
workers, in ``--rounds`` interleaved rounds on the same kind of runs (fresh copies, so nothing is
cached): medians, per-round ratios, CPU seconds and serve's time per phase; (2) the acceptance run: ``--runs`` runs from 4 rigs by serve with 2 workers while one
worker is SIGKILLed mid-task: every run in the catalogue exactly once, no staging left, and the growth /
CWSI plot of a plant seen in 5 runs. Scenes are randomised per seed (never tuned on); the machine's
load is printed too: the ratios only mean something on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

HOUR_NS = 3600 * 10**9
T0 = 1_765_000_000 * 10**9
RIGS = ("gantry-a1", "gantry-a2", "gantry-b1", "gantry-b2")
REPO = Path(__file__).resolve().parent.parent
# the environment a user's shell gives ``host process``: Dask's nanny writes its workers' settings
# (OMP_NUM_THREADS, MALLOC_TRIM_THRESHOLD_ ...) into this process's os.environ before it spawns them
USER_ENV = dict(os.environ)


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


def serial_inprocess(runs: list[Path]) -> dict:
    """host.process.process_run in this (warm) process, one run after another: the floor."""
    from host.process import process_run

    start, cpu = time.perf_counter(), time.process_time()
    for run in runs:
        process_run(run)
    seconds = time.perf_counter() - start
    return {"rate": len(runs) / seconds * 3600.0, "seconds": seconds, "cpu_s": time.process_time() - cpu}


def serial_cli(runs: list[Path]) -> dict:
    """What a user runs without serve: ``python -m host process RUN`` one run after another, a new
    process each (its imports paid every time), in this session."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    for run in runs:
        subprocess.run(
            [sys.executable, "-m", "host", "process", str(run)],
            check=True,
            timeout=900,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env={**USER_ENV, "PYTHONPATH": str(REPO)},
        )
    seconds = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"rate": len(runs) / seconds * 3600.0, "seconds": seconds, "cpu_s": cpu}


def serve(root: Path, workers: int, db: str | None, kill_after: int | None = None) -> dict:
    """Runs/hour of serve on ``root`` (cluster start not counted) and what the kill thread did."""
    from distributed import Client

    from host.facility import Facility, ServeOptions
    from host.facility.serve import local_cluster

    cluster = local_cluster(workers, logging.ERROR)
    client = Client(cluster, timeout=120)
    facility = Facility(  # registers the worker set-up: warm imports, cores shared out
        ServeOptions(root=root, db_url=db, once=True, poll_s=0.2, progress=open(os.devnull, "w")),
        client=client,
    )
    killed: list[int] = []
    if kill_after is not None:
        threading.Thread(target=_killer, args=(facility, client, kill_after, killed), daemon=True).start()
    from distributed import get_task_stream

    start, cpu = time.perf_counter(), _cluster_cpu(client) + time.process_time()
    try:
        with get_task_stream(client) as stream:  # Dask's own record of every task: where, when, how long
            counts = facility.serve()
        cpu = _cluster_cpu(client) + time.process_time() - cpu  # workers' and the coordinator's
    finally:
        facility.close()
        cluster.close()
    seconds = time.perf_counter() - start
    return {
        "counts": counts,
        "seconds": seconds,
        "rate": counts["done"] / seconds * 3600.0,
        "killed": killed,
        "cpu_s": cpu,
        "phases": {k: round(v, 2) for k, v in sorted(facility.timings.items())},
        "busy": busy_share(stream.data, seconds),
    }


def busy_share(tasks: list[dict], seconds: float) -> dict[str, float]:
    """Per worker, the share of the serve time it spent computing tasks (1.0: never idle)."""
    busy: dict[str, float] = {}
    for task in tasks:
        for part in task.get("startstops", ()):
            if part.get("action") == "compute":
                worker = str(task.get("worker", "?")).rsplit(":", 1)[-1]
                busy[worker] = busy.get(worker, 0.0) + part["stop"] - part["start"]
    return {w: round(b / seconds, 2) for w, b in sorted(busy.items())}


def _own_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _cluster_cpu(client) -> float:
    """CPU seconds the workers have used (a killed worker's are lost: only a bound)."""
    return float(sum(client.run(_own_cpu).values()))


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


def throughput(base: Path, n: int, rounds: int, size: dict) -> dict:
    """Serial (CLI and in-process) and serve with 1 and 2 workers, ``rounds`` times, interleaved (the
    order turns each round) so a change in the machine's load falls on all of them alike."""
    kinds = ["cli", "inprocess", "serve1", "serve2"]
    results: dict[str, list[dict]] = {k: [] for k in kinds}
    for r in range(rounds):
        order = kinds[r % len(kinds) :] + kinds[: r % len(kinds)]
        for kind in order:
            root = base / f"round{r}-{kind}"
            runs = make_runs(root, n, 1000 + 100 * r, size)  # each kind the same runs, fresh copies
            if kind == "cli":
                out = serial_cli(runs)
            elif kind == "inprocess":
                out = serial_inprocess(runs)
            else:
                out = serve(root, int(kind[-1]), None)
            results[kind].append(out)
            shutil.rmtree(root, ignore_errors=True)
        line = ", ".join(f"{k} {results[k][-1]['rate']:.0f}" for k in kinds)
        print(
            f"round {r + 1}/{rounds} ({n} runs each), runs/h: {line}; load {os.getloadavg()[0]:.1f}",
            flush=True,
        )
    return results


def report_throughput(results: dict) -> None:
    import statistics

    def med(kind: str, key: str = "rate") -> float:
        return statistics.median(x[key] for x in results[kind])

    cli, warm = med("cli"), med("inprocess")
    print(
        f"serial python -m host process (a process per run): {cli:.0f} runs/h, {med('cli', 'cpu_s'):.1f} CPU s"
    )
    print(
        f"serial process_run in one warm process:            {warm:.0f} runs/h = {warm / cli:.2f}x CLI,"
        f" {med('inprocess', 'cpu_s'):.1f} CPU s"
    )
    for w in (1, 2):
        kind = f"serve{w}"
        rate = med(kind)
        ratios = [s["rate"] / c["rate"] for s, c in zip(results[kind], results["cli"], strict=True)]
        print(
            f"serve, {w} worker(s): {rate:.0f} runs/h = {rate / cli:.2f}x CLI serial, {rate / warm:.2f}x warm"
            f" serial (per round vs CLI: {', '.join(f'{x:.2f}' for x in ratios)}); CPU {med(kind, 'cpu_s'):.1f} s"
        )
        last = results[kind][-1]
        print(f"  time per phase, summed over runs (last round): {last['phases']}")
        print(f"  share of the time each worker computed (Dask task stream, last round): {last['busy']}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs", type=int, default=40, help="acceptance runs (0: skip the acceptance run)")
    p.add_argument("--throughput-runs", type=int, default=8)
    p.add_argument("--rounds", type=int, default=3, help="interleaved throughput rounds (0: skip)")
    p.add_argument("--db", default=None, help="catalogue URL (default: SQLite beside the runs)")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--out", type=Path, default=None, help="keep the runs here (default: a temp folder)")
    args = p.parse_args()
    from agent.logs import setup_logging

    setup_logging("warning", "json", stream=sys.stderr)  # the in-process runs' stage logs: not here
    size = {"width": args.width, "height": args.width * 9 // 16, "fx": args.width * 0.78}
    base = args.out or Path(tempfile.mkdtemp(prefix="facility-bench-"))
    print(f"load average before: {os.getloadavg()}; {os.cpu_count()} cores")
    if args.rounds:
        report_throughput(throughput(base, args.throughput_runs, args.rounds, size))
    if not args.runs:
        return 0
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
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
