"""A phenotyping facility's processing: complete recorded runs found by content under a root folder,
each processed as one task graph on a Dask ``distributed`` cluster, traits into the catalogue.

Modules: discover (which folders hold a complete run, by their manifest and frames, never by name),
tasks (what runs on a worker: a pipeline into a private staging folder, then one atomic swap of
``products/``), serve (the coordinator loop: queue, submit, collect, record, progress), cli
(``python -m host serve``).
"""

from __future__ import annotations

from host.facility.discover import FoundRun, find_complete_runs, inspect_run
from host.facility.serve import Facility, ServeOptions

__all__ = ["Facility", "FoundRun", "ServeOptions", "find_complete_runs", "inspect_run"]
