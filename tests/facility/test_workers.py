"""Serve's workers share the machine's cores (OpenCV, BLAS and OpenMP threads = cores / workers, so two
workers on two cores run two busy threads, not four), come warm (the pipelines imported when the
worker starts, not in a run), and keep glibc's adaptive malloc (Dask's MALLOC_TRIM_THRESHOLD_ made
each run fault in 15x the pages)."""

from __future__ import annotations

import os
import sys

import pytest

from host.facility.workers import WARM_MODULES, WorkerSetup, threads_per_worker

pytestmark = pytest.mark.slow


def _state() -> dict:
    import cv2

    return {
        "cv2_threads": cv2.getNumThreads(),
        "omp": os.environ.get("OMP_NUM_THREADS"),
        "openblas": os.environ.get("OPENBLAS_NUM_THREADS"),
        "malloc_trim": os.environ.get("MALLOC_TRIM_THRESHOLD_"),
        "warm": [m for m in WARM_MODULES if m in sys.modules],
    }


def test_threads_are_shared_out_by_cores():
    assert threads_per_worker(2, 2) == 1 and threads_per_worker(2, 1) == 2 and threads_per_worker(8, 3) == 2
    assert threads_per_worker(2, 4) == 1 and threads_per_worker(None, 1) == 1  # always at least one


def test_workers_are_warm_and_share_the_cores(dask_client):
    from host.facility.workers import prepare_workers

    per_host = prepare_workers(dask_client)
    assert sum(per_host.values()) == 2
    states = list(dask_client.run(_state).values())
    share = str(threads_per_worker(os.cpu_count(), 2))
    for state in states:
        assert state["cv2_threads"] == int(share) and state["omp"] == share == state["openblas"]
        assert state["malloc_trim"] is None
        assert state["warm"] == list(WARM_MODULES)
    assert WorkerSetup.idempotent  # registered again by every coordinator: set up once per worker
