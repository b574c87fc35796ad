"""The facility's coordinator: find complete runs, queue them in the catalogue, submit each as one task
graph to a Dask cluster, record what comes back (traits, or the error), report progress.

The coordinator is the catalogue's only writer, so SQLite serves a facility as well as PostgreSQL does.
A run's state lives in the catalogue (queued / running / done / failed), so a coordinator that restarts
picks up where it stopped: runs it had in flight are queued again.
"""

from __future__ import annotations

import logging
import re
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import structlog

from agent.errors import ReconstructionError, StorageError
from host.catalogue import Catalogue, default_db_url, open_catalogue, rows_from_summary
from host.facility.discover import STAGING_PREFIX, RunFinder
from host.facility.tasks import commit_products, pipelines_of, remove_staging, run_pipeline
from host.runs import load_run

log = structlog.get_logger("phenorig.facility")

CLUSTER_START_TIMEOUT_S = 120.0


@dataclass
class ServeOptions:
    root: Path
    db_url: str | None = None
    workers: int = 2
    scheduler: str | None = None  # tcp://host:8786: a running cluster; None: a LocalCluster
    once: bool = False  # process what is there (and what lands meanwhile), then return
    poll_s: float = 2.0
    retry_failed: bool = False
    timeout_s: float = 0.0  # with once: give up after this long (0: no limit)
    progress: Any = field(default=None, repr=False)  # a file for the facility line (default stderr)


@dataclass
class InFlight:
    rig: str
    run_id: str
    path: str
    future: Any
    started: float


def local_cluster(workers: int, silence_logs: int = logging.WARNING) -> Any:
    """A LocalCluster of ``workers`` processes, one task thread each (a pipeline uses its own threads).
    Dask's statistical profiler is off: sampling every thread's stack every 10 ms made the Python-heavy
    pipelines 3x slower in a worker than in a plain process (measured: 28.5 s vs 9.6 s per thermal run)."""
    import dask
    from distributed import LocalCluster

    with dask.config.set({"distributed.worker.profile.enabled": False}):
        return LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=silence_logs,
        )


def unstaged(text: str, run_dir: Path) -> str:
    """An error names the staging view a pipeline ran in: name the run instead."""
    view = re.escape(str(run_dir.parent / f"{STAGING_PREFIX}{run_dir.name}-")) + r"[a-z_]+-[0-9a-f]{8}"
    return re.sub(view, str(run_dir), text)


class Facility:
    def __init__(self, options: ServeOptions, client: Any = None):
        self.options = options
        self.root = Path(options.root)
        self.catalogue: Catalogue = open_catalogue(options.db_url or default_db_url(self.root))
        self._own_cluster = None
        self.client = client or self._start_client()
        self.in_flight: dict[tuple[str, str], InFlight] = {}
        self.finder = RunFinder(self.root)
        self._upserted: dict[tuple[str, str], tuple[str, str]] = {}  # run -> (path, fingerprint) recorded
        self.stop = threading.Event()
        self._last_line = ""
        requeued = self.catalogue.requeue("running")  # in flight when the last coordinator stopped
        if options.retry_failed:
            requeued += self.catalogue.requeue("failed")
        log.info("facility serving", root=str(self.root), db=self.catalogue.url, requeued=requeued)

    def _start_client(self) -> Any:
        from distributed import Client

        if self.options.scheduler:
            return Client(self.options.scheduler, timeout=CLUSTER_START_TIMEOUT_S)
        self._own_cluster = local_cluster(self.options.workers)
        return Client(self._own_cluster, timeout=CLUSTER_START_TIMEOUT_S)

    def close(self) -> None:
        for flight in self.in_flight.values():  # not finished: queued again for the next coordinator
            flight.future.cancel()
            self.catalogue.requeue(runs=[(flight.rig, flight.run_id)])
        self.in_flight.clear()
        self.client.close()
        if self._own_cluster is not None:
            self._own_cluster.close()
        self.catalogue.close()

    # -- the loop ------------------------------------------------------------------------------
    def scan(self) -> int:
        """Queue every complete run that is new or changed; returns how many runs were found."""
        runs, waiting = self.finder.scan()
        for run in runs:
            if self._upserted.get(run.key) != (run.path, run.fingerprint):  # one write per change
                self.catalogue.upsert_run(run.as_dict())
                self._upserted[run.key] = (run.path, run.fingerprint)
        if waiting:
            log.debug("runs not ready", count=len(waiting))
        return len(runs)

    def submit_queued(self) -> None:
        for run in self.catalogue.runs("queued"):
            key = (run["rig"], run["run_id"])
            if key in self.in_flight:
                continue
            self._submit(run)

    def _submit(self, run: dict[str, Any]) -> None:
        rig, run_id, path = run["rig"], run["run_id"], run["path"]
        remove_staging(Path(path))  # what a killed attempt left
        try:
            pipelines = pipelines_of(path)
            if not pipelines:
                raise ReconstructionError(f"{path}: no pipeline applies to this run's streams and poses")
        except (ReconstructionError, StorageError, ValueError) as exc:
            self._failed(rig, run_id, str(exc))
            return
        tag = uuid.uuid4().hex[:8]
        parts = [
            self.client.submit(run_pipeline, path, p, key=f"pipeline-{rig}-{run_id}-{p}-{tag}", pure=False)
            for p in pipelines
        ]
        commit = self.client.submit(
            commit_products, path, parts, key=f"commit-{rig}-{run_id}-{tag}", pure=False
        )
        self.in_flight[(rig, run_id)] = InFlight(rig, run_id, path, commit, time.monotonic())
        self.catalogue.set_state(rig, run_id, "running")
        log.info("run submitted", rig=rig, run=run_id, step="submit", pipelines=pipelines)

    def collect(self, timeout: float) -> int:
        """Record the runs whose graph finished (waiting up to ``timeout``); returns how many."""
        from distributed import wait

        if not self.in_flight:
            self.stop.wait(timeout)
            return 0
        try:
            wait([f.future for f in self.in_flight.values()], timeout=timeout, return_when="FIRST_COMPLETED")
        except TimeoutError:
            return 0
        finished = [k for k, f in self.in_flight.items() if f.future.done()]
        for key in finished:
            self._record(self.in_flight.pop(key))
        return len(finished)

    def _record(self, flight: InFlight) -> None:
        waited = time.monotonic() - flight.started
        try:
            summary = flight.future.result()
            run = load_run(flight.path)
            rows = rows_from_summary(summary, run.manifest, run.frames)
        except Exception as exc:  # noqa: BLE001  (any pipeline error is the run's, recorded with it)
            error = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
            self._failed(flight.rig, flight.run_id, unstaged(error, Path(flight.path)))
            remove_staging(Path(flight.path))
            return
        worker = ",".join(summary.get("workers") or [])
        seconds = float(sum((summary.get("seconds") or {}).values()))  # processing, not queueing
        self.catalogue.replace_traits(flight.rig, flight.run_id, rows, seconds=seconds, worker=worker)
        log.info(
            "run done",
            rig=flight.rig,
            run=flight.run_id,
            step="done",
            traits=len(rows),
            seconds=round(seconds, 1),
            since_submit_s=round(waited, 1),
        )

    def _failed(self, rig: str, run_id: str, error: str) -> None:
        self.catalogue.set_state(rig, run_id, "failed", error=error[:2000])
        log.error("run failed", rig=rig, run=run_id, step="failed", error=error[:500])

    def progress_line(self) -> str:
        c = self.catalogue.counts()
        return " ".join(f"{s}={c[s]}" for s in ("queued", "running", "done", "failed"))

    def _report(self) -> None:
        line = self.progress_line()
        if line != self._last_line:
            self._last_line = line
            print(f"facility: {line}", file=self.options.progress or sys.stderr, flush=True)
            log.info("facility progress", **self.catalogue.counts())

    def serve(self) -> dict[str, int]:
        """Scan, submit, collect until stopped (or, with ``once``, until nothing is left to do)."""
        start = time.monotonic()
        next_scan = 0.0
        while not self.stop.is_set():
            if time.monotonic() >= next_scan:
                self.scan()
                next_scan = time.monotonic() + self.options.poll_s
            self.submit_queued()
            self._report()
            if self.options.once and not self.in_flight and not self.catalogue.runs("queued"):
                break
            if (
                self.options.once
                and self.options.timeout_s
                and time.monotonic() - start > self.options.timeout_s
            ):
                raise TimeoutError(
                    f"serve --once: not finished after {self.options.timeout_s:.0f} s ({self.progress_line()})"
                )
            self.collect(min(self.options.poll_s, 1.0))
        self._report()
        return self.catalogue.counts()
