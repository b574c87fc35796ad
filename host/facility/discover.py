"""Which folders under a root hold a complete recorded run: decided by content, never by name.

A run is a folder with a ``manifest.json`` that validates as a run manifest, whose status is
``complete``, whose received frame count reaches the expected one, and whose ``frames.jsonl`` lists at
least that many frames whose files exist. The rig and run id come from the manifest. The fingerprint
(the frame index and the identity fields) changes only when the run's content does, so a run is
processed again only if it was re-recorded.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agent.errors import StorageError
from host.catalogue.rows import plan_of, plant_of, run_time_utc
from host.runs import FRAMES_INDEX, MANIFEST

STAGING_PREFIX = ".facility-"  # per-attempt work folders beside the runs (hidden: never a run)
SKIP_FOLDERS = {"products", "frames"}


@dataclass(frozen=True)
class FoundRun:
    path: str
    rig: str
    run_id: str
    fingerprint: str
    time_utc: str
    plan: str | None
    plant_id: str | None

    @property
    def key(self) -> tuple[str, str]:
        return (self.rig, self.run_id)

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _frames(run_dir: Path) -> tuple[list[dict[str, Any]], bytes]:
    index = run_dir / FRAMES_INDEX
    data = index.read_bytes() if index.exists() else b""
    frames = []
    for line in data.splitlines():
        try:
            frames.append(json.loads(line))
        except ValueError:
            continue  # a torn last line: that frame is not stored, the count below says so
    return frames, data


def inspect_run(run_dir: Path) -> FoundRun:
    """The run in ``run_dir`` if it is complete; StorageError saying why not otherwise."""
    from host.files.schemas import validate

    try:
        manifest = json.loads((run_dir / MANIFEST).read_text())
    except (OSError, ValueError) as exc:
        raise StorageError(f"{run_dir}: manifest unreadable ({exc})") from None
    validate(manifest, "run_manifest", str(run_dir / MANIFEST))
    for key in ("rig", "run_id"):
        if not isinstance(manifest.get(key), str) or not manifest[key]:
            raise StorageError(f"{run_dir}: the manifest names no {key}")
    expected, received = manifest.get("expected_frames"), manifest.get("received_frames")
    if manifest.get("status") != "complete":
        raise StorageError(f"{run_dir}: status {manifest.get('status')!r}, not complete")
    if not isinstance(expected, int) or expected <= 0 or not isinstance(received, int) or received < expected:
        raise StorageError(f"{run_dir}: {received} of {expected} frames received")
    frames, index = _frames(run_dir)
    present = [f for f in frames if isinstance(f.get("file"), str) and (run_dir / f["file"]).is_file()]
    if len(present) < expected:
        raise StorageError(f"{run_dir}: {len(present)} of {expected} frame files on disk")
    digest = hashlib.sha256(index)
    digest.update(json.dumps([manifest["rig"], manifest["run_id"], expected]).encode())
    return FoundRun(
        path=str(run_dir),
        rig=manifest["rig"],
        run_id=manifest["run_id"],
        fingerprint=digest.hexdigest()[:32],
        time_utc=run_time_utc(manifest, frames),
        plan=plan_of(manifest),
        plant_id=plant_of(manifest),
    )


def _stamp(folder: Path) -> tuple:
    """What changes when a run's content does (cheap: two stat calls)."""
    out = []
    for name in (MANIFEST, FRAMES_INDEX):
        try:
            st = (folder / name).stat()
            out.append((st.st_mtime_ns, st.st_size))
        except OSError:
            out.append(None)
    return tuple(out)


class RunFinder:
    """``find_complete_runs`` that re-reads only the folders whose manifest or frame index changed
    since the last scan (a facility root holds thousands of runs; most never change again)."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self._known: dict[str, tuple[tuple, FoundRun | str]] = {}

    def scan(self) -> tuple[list[FoundRun], dict[str, str]]:
        runs, waiting = [], {}
        for folder in run_folders(self.root):
            stamp = _stamp(folder)
            known = self._known.get(str(folder))
            if known is None or known[0] != stamp:
                try:
                    result: FoundRun | str = inspect_run(folder)
                except (StorageError, ValueError) as exc:
                    result = str(exc)
                known = self._known[str(folder)] = (stamp, result)
            if isinstance(known[1], FoundRun):
                runs.append(known[1])
            else:
                waiting[str(folder)] = known[1]
        return runs, waiting


def run_folders(root: Path) -> list[Path]:
    """Every folder under ``root`` with a manifest; the walk skips products, frames and hidden
    (staging) folders, and does not look inside a run."""
    found = []
    for folder, subfolders, files in os.walk(root):
        subfolders[:] = sorted(d for d in subfolders if not d.startswith(".") and d not in SKIP_FOLDERS)
        if MANIFEST in files:
            subfolders[:] = []  # a run holds no runs
            found.append(Path(folder))
    return found


def find_complete_runs(root: Path) -> tuple[list[FoundRun], dict[str, str]]:
    """(complete runs, {folder: why it is not ready}) for every folder under ``root`` that has a manifest."""
    return RunFinder(root).scan()
