"""What runs on a worker. Each pipeline of a run writes into its own staging folder (a view of the
run: links to its manifest, frame index and frames, a private ``products/``); the commit task merges
them and swaps ``products/`` in with two renames. A worker killed at any point leaves only a hidden
staging folder, which the coordinator removes before the retry: products are never half-written and
never duplicated.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import structlog

from agent.fsutil import atomic_write, fsync_dir
from host.facility.discover import STAGING_PREFIX

log = structlog.get_logger("phenorig.facility")

SUMMARY_FILE = "facility_summary.json"
_TEXT_PRODUCTS = (".json", ".csv", ".jsonl", ".txt")


def staging_folders(run_dir: Path) -> list[Path]:
    """Every attempt's work folder of this run (they sit beside it, in the rig folder)."""
    return sorted(run_dir.parent.glob(f"{STAGING_PREFIX}{run_dir.name}-*"))


def remove_staging(run_dir: Path) -> int:
    """Remove what killed attempts left (the coordinator calls this before (re)submitting a run)."""
    folders = staging_folders(Path(run_dir))
    for folder in folders:
        shutil.rmtree(folder, ignore_errors=True)
    return len(folders)


def _stage(run_dir: Path, tag: str) -> Path:
    stage = run_dir.parent / f"{STAGING_PREFIX}{run_dir.name}-{tag}-{uuid.uuid4().hex[:8]}"
    stage.mkdir()
    for entry in run_dir.iterdir():  # everything a pipeline may read (calibration files too), not products
        if entry.name != "products":
            (stage / entry.name).symlink_to(entry.resolve())
    (stage / "products").mkdir()
    return stage


def run_pipeline(run_dir: str, pipeline: str) -> dict[str, Any]:
    """One pipeline of one run through host.process's public entry, into a fresh staging folder."""
    from host.process import process_run

    _worker_logging()
    start = time.perf_counter()
    stage = _stage(Path(run_dir), pipeline)
    log.info("pipeline started", run=run_dir, step=pipeline, worker=worker_name())
    summary = process_run(stage, [pipeline])
    seconds = time.perf_counter() - start
    log.info("pipeline done", run=run_dir, step=pipeline, seconds=round(seconds, 2))
    return {
        "pipeline": pipeline,
        "stage": str(stage),
        "summary": summary,
        "seconds": seconds,
        "worker": worker_name(),
    }


_logging_ready = False


def _worker_logging() -> None:
    """A worker process logs structlog JSON lines to its stderr, like the host (stdout stays clean)."""
    global _logging_ready
    if not _logging_ready:
        from agent.logs import setup_logging

        setup_logging("info", "json", stream=sys.stderr, role="worker")
        _logging_ready = True


def _rewrite_paths(folder: Path, old: str, new: str) -> None:
    """Products name their run's folder: make them name the run, not the staging view."""
    for path in folder.rglob("*"):
        if path.is_file() and path.suffix in _TEXT_PRODUCTS:
            text = path.read_text(encoding="utf-8", errors="surrogateescape")
            if old in text:
                atomic_write(path, text.replace(old, new).encode("utf-8", errors="surrogateescape"))


def _merge(parts: list[dict[str, Any]], run_dir: Path, into: Path) -> None:
    into.mkdir()
    for part in parts:
        products = Path(part["stage"]) / "products"
        _rewrite_paths(products, part["stage"], str(run_dir))
        for entry in products.iterdir():
            target = into / entry.name
            if target.exists():  # two pipelines wrote one name: keep both, the second prefixed
                target = into / f"{part['pipeline']}_{entry.name}"
            entry.rename(target)


def commit_products(run_dir: str, parts: list[dict[str, Any]]) -> dict[str, Any]:
    """Merge the pipelines' staging products into ``<run>/products`` atomically; returns the run's
    summary (the shape of ``host process``'s), paths naming the run."""
    run = Path(run_dir)
    fresh = run.parent / f"{STAGING_PREFIX}{run.name}-commit-{uuid.uuid4().hex[:8]}"
    _merge(parts, run, fresh)
    summary: dict[str, Any] = {"run": run_dir, "pipelines": [], "ok": True}
    for part in parts:
        text = json.dumps(part["summary"], default=str).replace(part["stage"], run_dir)
        s = json.loads(text)
        summary["pipelines"].append(part["pipeline"])
        summary[part["pipeline"]] = s.get(part["pipeline"])
        summary["ok"] = summary["ok"] and bool(s.get("ok", True))
        summary["status"] = s.get("status")
        if "warning" in s:
            summary["warning"] = s["warning"]
    summary["seconds"] = {p["pipeline"]: round(p["seconds"], 3) for p in parts}
    summary["workers"] = sorted({p["worker"] for p in parts})
    atomic_write(fresh / SUMMARY_FILE, json.dumps(summary, indent=2, default=str))
    current = run / "products"
    old = run.parent / f"{STAGING_PREFIX}{run.name}-old-{uuid.uuid4().hex[:8]}"
    if current.exists():
        os.rename(current, old)
    os.rename(fresh, current)  # between the two renames a crash leaves no products: the retry redoes
    fsync_dir(run)
    fsync_dir(run.parent)
    # the merged stages, the old products, and what attempts on killed workers left (the graph's
    # pipelines are all done here, and the coordinator runs one graph per run)
    remove_staging(run)
    return summary


def pipelines_of(run_dir: str) -> list[str]:
    """The pipelines ``host process`` would run on this run (its own detection, without running them)."""
    from host.process import run_kind
    from host.runs import load_run

    run = load_run(run_dir)
    frames = run.frames
    scenes = {(f.get("ground_truth") or {}).get("scene") for f in frames} - {None}
    rigs = {"conveyor" for f in frames if "conveyor" in str(f.get("rig", ""))}
    plan = (run.manifest.get("plan") or {}).get("kind")
    streams = {f["stream"] for f in frames}
    poses = {k for f in frames for k in (f.get("pose") or {})}
    return run_kind(streams, poses, scenes, plan, rigs)


def worker_name() -> str:
    """The Dask worker's address (or host:pid outside a worker), for logs and the catalogue."""
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return f"{socket.gethostname()}:{os.getpid()}"
