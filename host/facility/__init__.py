"""A phenotyping facility's processing: complete recorded runs found by content under a root folder,
each processed as one task graph on a Dask ``distributed`` cluster, traits into the catalogue.

Modules: discover (which folders hold a complete run, by their manifest and frames, never by name),
inbox (the recorder's completion notes: a run queued the moment it is complete, the scan as fallback),
tasks (what runs on a worker: a pipeline into a private staging folder, then one atomic swap of
``products/``), workers (warm workers that share the cores), serve (the coordinator loop: queue,
submit, collect, record, progress), cli (``python -m host serve``).

The names below are imported on first use: the recorder imports ``host.facility.inbox`` without
loading Dask.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Facility": "host.facility.serve",
    "ServeOptions": "host.facility.serve",
    "FoundRun": "host.facility.discover",
    "find_complete_runs": "host.facility.discover",
    "inspect_run": "host.facility.discover",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'host.facility' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
