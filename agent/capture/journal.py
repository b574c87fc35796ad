"""The run journal: an append-only, fsynced record of each run on the board.

One file per run, ``<journal_dir>/<run_id>.journal``, one JSON record a line, each line ending in its
own CRC-32 (``<json>\\t<crc>``), fsynced before the engine moves on. Records:

- ``plan``: the run's manifest (plan name, plan spec, step count and digest, expected frames);
- ``state``: every state change (``to``; for ``paused``, ``paused_by``: ``user``, ``suspender`` or
  ``shutdown``, with ``suspended_by`` naming the condition; ``interrupted`` when the agent stopped
  mid-run, written by the shutdown itself or, after a crash or power cut, by the restart);
- ``step``: a step completed (its frames are in the spool, fsynced, before this line is written).

After a crash or power cut the journal says exactly where the run is: the last line may be torn (its
CRC does not match, or it has no newline); it is cut off on load and that step is simply done again.
A run whose last state is not final is *unfinished* and is resumed from the step after the last
contiguous completed one, so there are no gaps (every step below is done) and no duplicates (the frame
identity of a re-done step is the same, and the spool and the host de-duplicate by it).
"""

from __future__ import annotations

import json
import os
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import structlog

from agent.capture.folder_lock import lock_folder
from agent.errors import StorageError
from agent.fsutil import fsync_dir

log = structlog.get_logger("phenorig.journal")

SUFFIX = ".journal"
FINAL_STATES = {"completed", "aborted", "faulted"}


def _line(record: dict[str, Any]) -> bytes:
    body = json.dumps(record, separators=(",", ":"), default=str)
    return f"{body}\t{zlib.crc32(body.encode()) & 0xFFFFFFFF:08x}\n".encode()


def _parse(line: bytes) -> dict[str, Any] | None:
    """One journal line, or None if it is torn or corrupt."""
    if not line.endswith(b"\n"):
        return None
    body, sep, crc = line[:-1].rpartition(b"\t")
    if not sep:
        return None
    try:
        if f"{zlib.crc32(body) & 0xFFFFFFFF:08x}" != crc.decode():
            return None
        record = json.loads(body)
    except (UnicodeDecodeError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def _paused_by(record: dict[str, Any]) -> str | None:
    """Who paused the run; journals written before ``paused_by`` existed are read by their other keys."""
    if record.get("to") not in ("paused", "pausing"):
        return None
    if record.get("paused_by") in ("user", "suspender", "shutdown"):
        return record["paused_by"]
    if record.get("to") == "pausing":
        return "user"
    if record.get("suspended_by"):
        return "suspender"
    return "shutdown" if record.get("interrupted") else "user"


@dataclass
class JournaledRun:
    """What a journal file says about a run."""

    path: Path
    manifest: dict[str, Any]
    state: str
    interrupted: bool = False
    paused_by: str | None = None  # "user", "suspender" or "shutdown" while the run is paused
    suspended_by: str | None = None
    completed_steps: set[int] = field(default_factory=set)
    frames: int = 0
    torn_lines: int = 0

    @property
    def run_id(self) -> str:
        return self.manifest["run_id"]

    @property
    def finished(self) -> bool:
        return self.state in FINAL_STATES

    @property
    def user_paused(self) -> bool:
        """Paused because a person asked: stays paused after a restart. A run held by a suspender or
        stopped by a shutdown or crash carries on by itself."""
        return self.state in ("paused", "pausing") and self.paused_by == "user"

    @property
    def next_step(self) -> int:
        """The first step not completed: everything below it is done (no gaps)."""
        n = 0
        while n in self.completed_steps:
            n += 1
        return n


class RunJournal:
    """The open journal of one run: appends fsynced records."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._lock = threading.Lock()
        try:
            self._fh = open(self.path, "ab", buffering=0)
        except OSError as exc:
            raise StorageError(f"cannot open run journal {self.path}: {exc}") from exc
        # a new file's directory entry must be durable too, or a power cut can lose the whole journal
        fsync_dir(self.path.parent)

    def append(self, record: dict[str, Any]) -> None:
        record = {**record, "time_ns": record.get("time_ns") or time.time_ns()}
        data = _line(record)
        with self._lock:
            try:
                self._fh.write(data)
                os.fsync(self._fh.fileno())
            except (OSError, ValueError) as exc:
                raise StorageError(f"run journal write failed ({self.path}): {exc}") from exc

    def plan(self, manifest: dict[str, Any]) -> None:
        self.append({"type": "plan", "manifest": manifest})

    def state(self, to: str, **extra: Any) -> None:
        self.append({"type": "state", "to": to, **extra})

    def step(self, index: int, frames: int) -> None:
        self.append({"type": "step", "step": index, "frames": frames})

    def close(self) -> None:
        with self._lock:
            try:
                self._fh.close()
            except OSError:
                pass


class Journal:
    """The journal folder: creates run journals and finds unfinished runs after a restart."""

    def __init__(self, root: Path):
        self.root = Path(root)
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StorageError(f"cannot create the journal folder {self.root}: {exc}") from exc
        lock_folder(self.root, "journal")  # one agent per journal: a second one is refused

    def path_of(self, run_id: str) -> Path:
        return self.root / f"{run_id}{SUFFIX}"

    def create(self, manifest: dict[str, Any]) -> RunJournal:
        path = self.path_of(manifest["run_id"])
        if path.exists():
            raise StorageError(f"a journal for run {manifest['run_id']} already exists")
        journal = RunJournal(path)
        journal.plan(manifest)
        return journal

    def reopen(self, run_id: str) -> RunJournal:
        return RunJournal(self.path_of(run_id))

    def load(self, path: Path) -> JournaledRun | None:
        """Read one journal; a torn tail is cut off (on disk too, so appends continue cleanly)."""
        try:
            raw = Path(path).read_bytes()
        except OSError as exc:
            log.warning("journal unreadable", path=str(path), error=str(exc))
            return None
        run: JournaledRun | None = None
        good_bytes = 0
        torn = 0
        pos = 0
        for line in raw.splitlines(keepends=True):
            record = _parse(line)
            if record is None:
                torn = 1  # everything from the first bad line on is untrusted
                break
            pos += len(line)
            good_bytes = pos
            kind = record.get("type")
            if kind == "plan":
                run = JournaledRun(path=Path(path), manifest=record["manifest"], state="idle")
            elif run is None:
                continue
            elif kind == "state":
                run.state = record["to"]
                run.interrupted = bool(record.get("interrupted"))
                run.suspended_by = record.get("suspended_by")
                run.paused_by = _paused_by(record)
            elif kind == "step":
                run.completed_steps.add(int(record["step"]))
                run.frames += int(record.get("frames", 0))
        if torn or good_bytes < len(raw):
            log.warning(
                "journal has a torn tail; cut off", path=str(path), dropped_bytes=len(raw) - good_bytes
            )
            try:
                with open(path, "r+b") as fh:
                    fh.truncate(good_bytes)
                    os.fsync(fh.fileno())
            except OSError as exc:
                raise StorageError(f"cannot repair torn journal {path}: {exc}") from exc
        if run is not None:
            run.torn_lines = torn
        return run

    def runs(self) -> list[JournaledRun]:
        out = []
        for path in sorted(self.root.glob(f"*{SUFFIX}")):
            run = self.load(path)
            if run is not None:
                out.append(run)
        return out

    def prune(self, keep_finished: int = 500) -> int:
        """Delete the oldest journals of finished runs beyond ``keep_finished`` (an SD card is small);
        unfinished ones are never deleted. Returns how many were removed."""
        finished = sorted(
            (r for r in self.runs() if r.finished), key=lambda r: (r.manifest.get("created_ns", 0), r.run_id)
        )
        doomed = finished[: max(0, len(finished) - keep_finished)]
        for run in doomed:
            try:
                run.path.unlink()
            except OSError as exc:
                log.warning("cannot delete an old journal", path=str(run.path), error=str(exc))
        return len(doomed)

    def unfinished(self) -> list[JournaledRun]:
        """Runs whose journal ends in a non-final state, oldest first."""
        return sorted(
            (r for r in self.runs() if not r.finished),
            key=lambda r: (r.manifest.get("created_ns", 0), r.run_id),
        )
