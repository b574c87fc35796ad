"""The cluster's workers as a facility needs them: warm (the pipelines imported once per worker, not per
task) and sharing the cores instead of fighting for them (each worker's OpenCV, BLAS and OpenMP use
cores / workers-on-that-machine threads, so two workers on two cores do not run four busy threads).
"""

from __future__ import annotations

import logging
import os
import time
from collections import Counter
from typing import Any

import structlog
from distributed.diagnostics.plugin import WorkerPlugin

log = structlog.get_logger("phenorig.facility")

# what every pipeline task imports: paid once when the worker starts (1-3 s), never inside a run
WARM_MODULES = ("cv2", "host.process", "host.stereo", "host.thermal", "matplotlib.pyplot")
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
# Dask sets MALLOC_TRIM_THRESHOLD_=65536 in its workers to hand memory back to the OS sooner. Setting it
# at all turns off glibc's adaptive mmap threshold, so every large numpy temporary of a pipeline is
# mmap'd and unmapped again: measured on a gantry run, 190k page faults and +0.7 s of system time per
# run (+30 % CPU) against 13k faults in a plain process. A pipeline worker runs one run at a time and
# frees it all at the end, so the adaptive default is the right one.
DASK_MALLOC_TRIM = ("MALLOC_TRIM_THRESHOLD_", "65536")


def threads_per_worker(cores: int | None, workers_here: int) -> int:
    """Cores shared out between the workers on one machine (at least one thread each)."""
    return max(1, (cores or 1) // max(1, workers_here))


def local_cluster(workers: int, silence_logs: int = logging.WARNING) -> Any:
    """A LocalCluster of ``workers`` processes, one task thread each (a pipeline uses its own threads).
    Dask's statistical profiler is off: sampling every thread's stack every 10 ms made the Python-heavy
    pipelines 3x slower in a worker than in a plain process (measured: 28.5 s vs 9.6 s per thermal run).
    BLAS/OpenMP thread counts are set in the environment before each worker process starts (they are
    read once, when numpy loads); OpenCV's is set by ``WorkerSetup``."""
    import dask
    from distributed import LocalCluster

    threads = str(threads_per_worker(os.cpu_count(), workers))
    environ = dict(dask.config.get("distributed.nanny.pre-spawn-environ", {}) or {})
    environ.update({name: threads for name in THREAD_ENV})
    environ[DASK_MALLOC_TRIM[0]] = None  # None: Dask leaves the variable out
    if os.environ.get(DASK_MALLOC_TRIM[0]) == DASK_MALLOC_TRIM[1]:
        # an earlier cluster in this process wrote Dask's value into os.environ (the nanny does,
        # before it spawns): a worker would inherit it from there
        del os.environ[DASK_MALLOC_TRIM[0]]
    settings = {"distributed.worker.profile.enabled": False, "distributed.nanny.pre-spawn-environ": environ}
    with dask.config.set(settings):
        return LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=silence_logs,
        )


def workers_per_host(client: Any) -> dict[str, int]:
    """How many workers each machine of the cluster runs (by the host part of their address)."""
    workers = client.scheduler_info(n_workers=-1).get("workers", {})
    return dict(
        Counter(info.get("host") or addr.split("://")[-1].rsplit(":", 1)[0] for addr, info in workers.items())
    )


class WorkerSetup(WorkerPlugin):
    """A Dask worker plugin: on every worker (those there now and any that join or restart after a
    crash) set OpenCV's thread count to the worker's share of its machine's cores and import the
    pipelines, so a task's time is the run's, not the worker's start-up."""

    idempotent = True
    name = "phenorig-worker-setup"

    def __init__(self, per_host: dict[str, int], modules: tuple[str, ...] = WARM_MODULES):
        self.per_host = dict(per_host)
        self.modules = tuple(modules)

    def setup(self, worker: Any) -> None:
        import importlib

        from host.facility.tasks import worker_logging

        worker_logging()  # structlog JSON on the worker's stderr, before the first line
        start = time.perf_counter()
        host = getattr(worker, "ip", None) or ""
        threads = threads_per_worker(
            os.cpu_count(), self.per_host.get(host, max(self.per_host.values(), default=1))
        )
        os.environ.setdefault("MPLBACKEND", "Agg")  # a worker has no display
        for module in self.modules:
            importlib.import_module(module)
        import cv2

        cv2.setNumThreads(threads)
        try:
            from threadpoolctl import threadpool_limits

            threadpool_limits(threads)  # BLAS already loaded by a remote worker's own start-up
        except ImportError:
            pass
        log.info(
            "worker ready",
            step="worker_setup",
            worker=getattr(worker, "address", "?"),
            threads=threads,
            seconds=round(time.perf_counter() - start, 2),
        )

    def teardown(self, worker: Any) -> None:
        pass


def prepare_workers(client: Any) -> dict[str, int]:
    """Register ``WorkerSetup`` on the client's cluster (it runs on each worker now and on each worker
    that starts later); returns the workers per host it shared the cores by."""
    per_host = workers_per_host(client)
    client.register_plugin(WorkerSetup(per_host))
    return per_host
