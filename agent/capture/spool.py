"""Store-and-forward spool on the board: every frame is written here before it is published, and
deleted only after the host acknowledges it. Bounded: ``put`` raises ``SpoolFull`` rather than drop,
and the engine suspends the run until acknowledgements free room.

Layout: one file per frame set (the streams of one trigger that reach ``put_set`` together),
``<spool>/<run_id>/<step>.<camera>.<stream>[+<stream>...].frame``: a magic line, then per frame the
metadata length (8 bytes, big endian), the metadata JSON (incl. the CRC-32C and length of the payload)
and the payload. A set costs one preallocated file written in one ``writev`` (no joined copy), one data
flush (``fdatasync``) and one fsync of the run folder so the new name survives a power cut; only then
does ``put_set`` return and the frames count as spooled. (One file per frame cost a data flush per
frame and a folder fsync, each a journal commit: 0.7 of the disk's fsynced write rate; bench/
throughput.py measures both.) A file is self-checking, so no rename is needed to tell a whole file from
a torn one: a power cut mid-write leaves a file that fails its lengths or a checksum (older versions
left a ``.tmp``). ``recover()`` finds those on start-up, moves them to ``_torn/`` and lists them in
``torn`` (run, step, why) so the engine re-captures the step; they are never published. A file is
deleted once every frame in it is acknowledged; after a restart the still-present frames of a partly
acknowledged file are offered again (the host de-duplicates by frame identity).
"""

from __future__ import annotations

import errno
import json
import os
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import structlog

from agent.capture.folder_lock import lock_folder
from agent.codec import checksum, verify
from agent.errors import SpoolFull, StorageError
from agent.fsutil import fsync_dir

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


def _write_synced(path: Path, parts: tuple[bytes | bytearray, ...]) -> None:
    """Write ``parts`` as one preallocated file and flush its data (the caller fsyncs the folder)."""
    total = sum(len(p) for p in parts)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        if total and hasattr(os, "posix_fallocate"):
            try:  # one extent up front: no allocation work between the write and the flush
                os.posix_fallocate(fd, 0, total)
            except OSError as exc:
                if exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL):
                    raise  # ENOSPC and friends are real
        views = [memoryview(p) for p in parts]
        while views:  # writev may write less than asked (signals, pipes, some filesystems)
            written = os.writev(fd, views)
            while views and written >= len(views[0]):
                written -= len(views[0])
                views.pop(0)
            if views and written:
                views[0] = views[0][written:]
        (os.fdatasync if hasattr(os, "fdatasync") else os.fsync)(fd)
    finally:
        os.close(fd)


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
        self._index: dict[str, tuple[Path, int]] = {}  # frame_id -> (file, payload bytes)
        self._files: dict[Path, set[str]] = {}  # file -> the frames in it not yet acknowledged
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
    def put(self, meta: dict[str, Any], payload: bytes | bytearray) -> bool:
        """Write one frame durably. False if that frame identity is already spooled (a re-done step
        keeps the first complete copy). Raises ``SpoolFull`` (with ``needed`` bytes) when it does not fit."""
        return self.put_set([(meta, payload)])[0]

    def put_set(self, items: list[tuple[dict[str, Any], bytes | bytearray]]) -> list[bool]:
        """Write the frames of one frame set durably, as one file. Per item: False if that identity is
        already spooled. ``SpoolFull`` (with ``needed`` bytes) when the new ones do not all fit: then
        none is written, so a set is never half spooled for lack of room."""
        with self._lock:
            fresh = [i for i, (meta, _) in enumerate(items) if meta["frame_id"] not in self._index]
            ids = [items[i][0]["frame_id"] for i in fresh]
            if len(set(ids)) != len(ids) or len({items[i][0]["run_id"] for i in fresh}) > 1:
                raise ValueError(f"a frame set has one run and distinct frame identities: {ids}")
            needed = sum(len(items[i][1]) for i in fresh)
            if fresh and not self.has_room(needed):
                exc = SpoolFull(
                    f"spool {self.root} full ({self._used / 1e6:.2f} of "
                    f"{self.max_bytes / 1e6:.2f} MB) waiting for host acknowledgements"
                )
                exc.needed = needed  # type: ignore[attr-defined]
                raise exc
            if fresh:
                path = self._write_set([items[i] for i in fresh])
                self._add(path, [(fid, len(items[i][1])) for fid, i in zip(ids, fresh, strict=True)])
        done = set(fresh)
        return [i in done for i in range(len(items))]

    def _write_set(self, items: list[tuple[dict[str, Any], bytes | bytearray]]) -> Path:
        first = items[0][0]
        run_dir = self.root / first["run_id"]
        streams = "+".join(str(meta["stream"]) for meta, _ in items)
        path = run_dir / f"{frame_file_stem({**first, 'stream': streams})}{SUFFIX}"
        parts: list[bytes | bytearray] = [MAGIC]
        for meta, payload in items:
            size = len(payload)
            if not meta.get("checksum"):  # the publisher computed it; a direct caller may not have
                meta = {**meta, "checksum": checksum(payload), "checksum_algorithm": "crc32c"}
            meta = {**meta, "payload_bytes": size}
            header = json.dumps(meta, separators=(",", ":")).encode()
            parts += [len(header).to_bytes(8, "big") + header, payload]
        try:
            if not run_dir.exists():
                run_dir.mkdir(parents=True, exist_ok=True)
                fsync_dir(self.root)  # the new run folder itself must survive a power cut
            _write_synced(path, tuple(parts))
            fsync_dir(run_dir, strict=True)  # and so must the new file's name
        except OSError as exc:
            ids = ", ".join(str(meta["frame_id"]) for meta, _ in items)
            raise StorageError(f"spool write failed for {ids}: {exc}") from exc
        return path

    def _add(self, path: Path, frames: list[tuple[str, int]]) -> None:
        for frame_id, size in frames:
            self._index[frame_id] = (path, size)
            self._used += size
            self.largest_entry = max(self.largest_entry, size)
        self._files.setdefault(path, set()).update(fid for fid, _ in frames)

    def ack(self, frame_ids: list[str]) -> int:
        """Forget acknowledged frames and delete every file none of whose frames is left; returns
        how many were removed."""
        removed = 0
        with self._lock:
            for fid in frame_ids:
                entry = self._index.pop(fid, None)
                if entry is None:
                    continue
                path, size = entry
                members = self._files.get(path, set())
                members.discard(fid)
                if not members:
                    self._files.pop(path, None)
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
            wanted = {
                fid: p
                for fid, (p, _size) in self._index.items()
                if (run_id is None or p.parent.name == run_id) and (frame_ids is None or fid in frame_ids)
            }
        for path in sorted(set(wanted.values()), key=lambda p: (p.parent.name, p.name)):
            records = self._read_verified(path)
            if records is None:
                if path.exists() and any(fid in self._index for fid, p in wanted.items() if p == path):
                    log.error("spooled frame set fails its checksum; not sent", file=str(path))
                continue
            for meta, payload in records:
                if meta.get("frame_id") in wanted and meta["frame_id"] in self._index:
                    yield meta, payload

    @staticmethod
    def _read_verified(path: Path) -> list[tuple[dict[str, Any], bytes]] | None:
        """The (metadata, payload) records of a spool file, or None if it is torn or corrupt."""
        try:
            data = path.read_bytes()
        except OSError:
            return None
        if not data.startswith(MAGIC):
            return None
        records, offset = [], len(MAGIC)
        while offset < len(data) or not records:
            if len(data) < offset + 8:
                return None
            size = int.from_bytes(data[offset : offset + 8], "big")
            try:
                meta = json.loads(data[offset + 8 : offset + 8 + size])
            except ValueError:
                return None
            start = offset + 8 + size
            if not isinstance(meta, dict) or not isinstance(meta.get("payload_bytes"), int):
                return None
            payload = data[start : start + meta["payload_bytes"]]
            try:
                if len(payload) != meta["payload_bytes"] or not verify(payload, meta):
                    return None
            except StorageError:  # an algorithm this agent does not know: not a frame it wrote
                return None
            records.append((meta, payload))
            offset = start + len(payload)
        return records

    def recover(self) -> list[TornEntry]:
        """Rebuild the index from disk; torn entries are moved aside and reported, never published."""
        with self._lock:
            self._index.clear()
            self._files.clear()
            self._used = 0
            self.torn = []
            for path in sorted(self.root.glob("*/*")):
                if path.parent.name == TORN_DIR:
                    continue
                if path.name.endswith(".tmp"):
                    self._quarantine(path, "write interrupted (power cut mid-file)")
                elif path.suffix == SUFFIX:
                    records = self._read_verified(path)
                    if records is None:
                        self._quarantine(path, "payload does not match its checksum (torn write)")
                        continue
                    self._add(path, [(meta["frame_id"], len(payload)) for meta, payload in records])
            for run_dir in self.root.iterdir():  # runs whose frames were all acknowledged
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
