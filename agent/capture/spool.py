"""Store-and-forward spool on the board: every frame is written here before it is published, and
deleted only after the host acknowledges it. Bounded: ``put`` raises ``SpoolFull`` rather than drop,
and the engine suspends the run until acknowledgements free room.

Layout: one file per frame, ``<spool>/<run_id>/<step>.<camera>.<stream>.frame``: a magic line, the
metadata length (8 bytes, big endian), the metadata JSON (incl. the CRC-32 of the payload) and the
payload. It is written to ``.tmp``, fsynced, renamed and the folder fsynced (two fsyncs a frame, so the
rename survives a power cut too). A power cut mid-write leaves a ``.tmp``; a medium that lost data leaves
a file that fails its lengths or checksum. ``recover()`` finds those on start-up, moves them to
``_torn/`` and lists them in ``torn`` (run, step, why) so the engine re-captures the step; they are never
published.
"""

from __future__ import annotations

import json
import os
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import structlog

from agent.capture.folder_lock import lock_folder
from agent.codec import checksum
from agent.errors import SpoolFull, StorageError
from agent.fsutil import atomic_write, fsync_dir

log = structlog.get_logger("phenorig.spool")

TORN_DIR = "_torn"
SUFFIX = ".frame"
MAGIC = b"PHENORIG-SPOOL-1\n"


def frame_file_stem(meta: dict[str, Any]) -> str:
    """``<step>.<camera>.<stream>``: sorts in capture order; names never contain a dot."""
    return f"{int(meta['step']):08d}.{meta['camera']}.{meta['stream']}"


@dataclass(frozen=True)
class TornEntry:
    run_id: str
    step: int | None
    entry: str
    why: str

    def to_dict(self) -> dict[str, Any]:
        return {"run_id": self.run_id, "step": self.step, "entry": self.entry, "why": self.why}


class Spool:
    def __init__(self, root: Path, max_bytes: int):
        self.root = Path(root)
        self.max_bytes = int(max_bytes)
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StorageError(f"cannot create the spool folder {self.root}: {exc}") from exc
        lock_folder(self.root, "spool")  # one agent per spool: a second one is refused
        self._lock = threading.Lock()
        self._room = threading.Condition(self._lock)
        self._index: dict[str, tuple[Path, int]] = {}  # frame_id -> (meta path, bytes)
        self._used = 0
        self.largest_entry = 0
        self.torn: list[TornEntry] = []
        self.recover()

    # -- state --------------------------------------------------------------------------------
    @property
    def used_bytes(self) -> int:
        return self._used

    def __len__(self) -> int:
        return len(self._index)

    def __contains__(self, frame_id: str) -> bool:
        return frame_id in self._index

    def status(self) -> dict[str, Any]:
        return {
            "frames": len(self._index),
            "used_mb": round(self._used / 1e6, 3),
            "max_mb": round(self.max_bytes / 1e6, 3),
            "torn": len(self.torn),
            "full": not self.has_room(max(self.largest_entry, 1)),
        }

    def has_room(self, nbytes: int) -> bool:
        return self._used + nbytes <= self.max_bytes

    def wait_for_room(self, nbytes: int, timeout: float) -> bool:
        """Block until ``nbytes`` fit (acknowledgements free room) or the timeout passes."""
        with self._room:
            return self._room.wait_for(lambda: self.has_room(nbytes), timeout)

    def frame_ids(self, run_id: str | None = None) -> list[str]:
        with self._lock:
            return [fid for fid, (p, _) in self._index.items() if run_id is None or p.parent.name == run_id]

    # -- writing ------------------------------------------------------------------------------
    def put(self, meta: dict[str, Any], payload: bytes) -> bool:
        """Write one frame durably. False if that frame identity is already spooled (a re-done step
        keeps the first complete copy). Raises ``SpoolFull`` (with ``needed`` bytes) when it does not fit."""
        frame_id = meta["frame_id"]
        size = len(payload)
        with self._lock:
            if frame_id in self._index:
                return False
            if not self.has_room(size):
                exc = SpoolFull(
                    f"spool {self.root} full ({self._used / 1e6:.2f} of "
                    f"{self.max_bytes / 1e6:.2f} MB) waiting for host acknowledgements"
                )
                exc.needed = size  # type: ignore[attr-defined]
                raise exc
            run_dir = self.root / meta["run_id"]
            new_dir = not run_dir.exists()
            stem = frame_file_stem(meta)
            meta = {**meta, "checksum": meta.get("checksum") or checksum(payload), "payload_bytes": size}
            header = json.dumps(meta, separators=(",", ":")).encode()
            path = run_dir / f"{stem}{SUFFIX}"
            try:
                run_dir.mkdir(parents=True, exist_ok=True)
                if new_dir:
                    fsync_dir(self.root)
                # fsyncs the file and run_dir: the rename itself must survive a power cut
                atomic_write(path, b"".join((MAGIC, len(header).to_bytes(8, "big"), header, payload)))
            except OSError as exc:
                raise StorageError(f"spool write failed for {frame_id}: {exc}") from exc
            self._index[frame_id] = (path, size)
            self._used += size
            self.largest_entry = max(self.largest_entry, size)
            return True

    def ack(self, frame_ids: list[str]) -> int:
        """Delete acknowledged frames; returns how many were removed."""
        removed = 0
        with self._lock:
            for fid in frame_ids:
                entry = self._index.pop(fid, None)
                if entry is None:
                    continue
                path, size = entry
                try:
                    path.unlink()
                except FileNotFoundError:
                    pass
                self._used -= size
                removed += 1
            if removed:
                self._room.notify_all()
        return removed

    # -- reading ------------------------------------------------------------------------------
    def pending(
        self, run_id: str | None = None, frame_ids: set[str] | None = None
    ) -> Iterator[tuple[dict[str, Any], bytes]]:
        """Unacknowledged frames in capture order, verified against their checksum.

        A frame acknowledged (deleted) while this iterates is skipped, not an error."""
        with self._lock:
            entries = [
                (fid, p)
                for fid, (p, _size) in self._index.items()
                if (run_id is None or p.parent.name == run_id) and (frame_ids is None or fid in frame_ids)
            ]
        entries.sort(key=lambda e: (e[1].parent.name, e[1].name))
        for fid, path in entries:
            got = self._read_verified(path)
            if got is None:
                if fid in self._index and path.exists():
                    log.error("spooled frame fails its checksum; not sent", frame_id=fid)
                continue
            yield got

    @staticmethod
    def _read_verified(path: Path) -> tuple[dict[str, Any], bytes] | None:
        """(metadata, payload) of a spool file, or None if it is torn or corrupt."""
        try:
            data = path.read_bytes()
        except OSError:
            return None
        n = len(MAGIC)
        if not data.startswith(MAGIC) or len(data) < n + 8:
            return None
        size = int.from_bytes(data[n : n + 8], "big")
        try:
            meta = json.loads(data[n + 8 : n + 8 + size])
        except ValueError:
            return None
        payload = data[n + 8 + size :]
        if (
            not isinstance(meta, dict)
            or meta.get("payload_bytes") != len(payload)
            or checksum(payload) != meta.get("checksum")
        ):
            return None
        return meta, payload

    def recover(self) -> list[TornEntry]:
        """Rebuild the index from disk; torn entries are moved aside and reported, never published."""
        with self._lock:
            self._index.clear()
            self._used = 0
            self.torn = []
            for path in sorted(self.root.glob("*/*")):
                if path.parent.name == TORN_DIR:
                    continue
                if path.name.endswith(".tmp"):
                    self._quarantine(path, "write interrupted (power cut mid-file)")
                elif path.suffix == SUFFIX:
                    got = self._read_verified(path)
                    if got is None:
                        self._quarantine(path, "payload does not match its checksum (torn write)")
                        continue
                    meta, payload = got
                    self._index[meta["frame_id"]] = (path, len(payload))
                    self._used += len(payload)
                    self.largest_entry = max(self.largest_entry, len(payload))
            for run_dir in (
                self.root.iterdir()
            ):  # (the .lock file is not a run folder)  # runs whose frames were all acknowledged
                if run_dir.is_dir() and run_dir.name != TORN_DIR and not any(run_dir.iterdir()):
                    run_dir.rmdir()
            return list(self.torn)

    def _quarantine(self, path: Path, why: str) -> None:
        bad = self.root / TORN_DIR
        bad.mkdir(exist_ok=True)
        os.replace(path, bad / f"{path.parent.name}_{path.name}")
        head = path.name.split(".", 1)[0]
        step = int(head) if head.isdigit() else None
        entry = TornEntry(
            run_id=path.parent.name, step=step, entry=f"{path.parent.name}/{path.name}", why=why
        )
        self.torn.append(entry)
        log.warning("torn spool entry quarantined", entry=entry.entry, why=why)
