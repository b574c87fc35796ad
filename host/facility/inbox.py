"""Completion notes: how the recorder tells ``host serve`` that a run is complete, at once.

When the recorder marks a run complete (every expected frame stored, the manifest saved) it writes
one small JSON note atomically into ``<out>/.completed-runs/`` (hidden: never taken for a run). Serve
looks into that folder on every turn of its loop (a listing of a folder that is usually empty, cheap
to do a few times a second), checks the run the note names by its content (``inspect_run``, the same
as the scan), queues it in the catalogue and only then deletes the note: a serve that crashes between
the two finds the note again and the catalogue's upsert is idempotent, so the run is queued once.
The folder scan stays as the fallback (a recorder on another machine, a note lost with a disk).

A note is a door: one that is not JSON, has unknown or wrongly typed fields, or names a path outside
the root is refused with one log line (once per file) and changes nothing; it stays for the operator.
"""

from __future__ import annotations

import json
import os
import time
import uuid
from pathlib import Path, PurePosixPath

import structlog
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from agent.fsutil import atomic_write

log = structlog.get_logger("phenorig.facility")

INBOX = ".completed-runs"
NOTE_SUFFIX = ".json"
MAX_NOTE_BYTES = 4096
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._:@+-]{0,127}$"


class CompletionNote(BaseModel):
    """One completed run, as the recorder announces it (path relative to the recorder's folder)."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
    rig: str = Field(pattern=NAME_PATTERN)
    run_id: str = Field(pattern=NAME_PATTERN)
    path: str = Field(min_length=1, max_length=1024)
    time_ns: int = Field(ge=0)
    frames: int = Field(ge=0, le=10**9)

    @field_validator("path")
    @classmethod
    def _inside_root(cls, value: str) -> str:
        p = PurePosixPath(value)
        if p.is_absolute() or ".." in p.parts or "\\" in value or "\x00" in value:
            raise ValueError("must be a relative path inside the runs folder (no '..', not absolute)")
        return value


def announce(out: Path, rig: str, run_id: str, run_dir: Path, frames: int) -> Path:
    """Write the note for a run that just became complete; returns the note's path."""
    out = Path(out)
    note = CompletionNote(
        rig=rig,
        run_id=run_id,
        path=Path(run_dir).resolve().relative_to(out.resolve()).as_posix(),
        time_ns=time.time_ns(),
        frames=frames,
    )
    folder = out / INBOX
    folder.mkdir(exist_ok=True)
    target = folder / f"{note.time_ns}-{uuid.uuid4().hex[:8]}{NOTE_SUFFIX}"
    atomic_write(target, note.model_dump_json())  # a reader sees the whole note or none
    return target


def _parse(path: Path) -> CompletionNote:
    if path.stat().st_size > MAX_NOTE_BYTES:
        raise ValueError(f"larger than {MAX_NOTE_BYTES} bytes")
    try:
        data = json.loads(path.read_bytes())
    except (ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"not JSON ({exc})") from None
    try:
        return CompletionNote.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(x) for x in first["loc"]) or "note"
        raise ValueError(f"{where}: {first['msg']}") from None


class Inbox:
    """The serve side: the notes waiting under ``root``, each read once, each refused at most once."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.folder = self.root / INBOX
        self._refused: set[str] = set()

    def pending(self) -> list[tuple[Path, CompletionNote]]:
        """The valid notes, oldest first (a bad note is logged once and left where it is)."""
        try:
            names = sorted(n for n in os.listdir(self.folder) if n.endswith(NOTE_SUFFIX))
        except FileNotFoundError:
            return []
        notes = []
        for name in names:
            if name in self._refused:
                continue
            path = self.folder / name
            try:
                notes.append((path, _parse(path)))
            except FileNotFoundError:
                continue  # taken meanwhile
            except (OSError, ValueError) as exc:
                self.refuse(path, str(exc))
        return notes

    def refuse(self, path: Path, why: str) -> None:
        """Log a note that cannot be taken, once; it stays where it is (the scan still finds runs)."""
        if path.name not in self._refused:
            self._refused.add(path.name)
            log.error("completion note refused", note=str(path), step="inbox", error=why)

    def run_dir(self, note: CompletionNote) -> Path:
        return self.root / note.path

    @staticmethod
    def done(path: Path) -> None:
        """The note's run is queued in the catalogue: the note has done its work."""
        try:
            path.unlink()
        except FileNotFoundError:
            pass
