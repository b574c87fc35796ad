"""Store-and-forward spool on the board: every frame is written here before it is published, and
deleted only after the host acknowledges it. Bounded: ``put`` raises ``SpoolFull`` rather than drop.

Layout: ``<spool>/<run_id>/<name>.bin`` (payload) and ``<name>.json`` (metadata incl. CRC-32 of the
payload). Both are written to a temporary name, fsynced and renamed, metadata last, so an entry with
metadata is complete; a power cut leaves only temporaries or a payload without metadata, which
``recover()`` finds on start-up and reports (never publishes).
"""

from __future__ import annotations

import json
import os
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import structlog

from agent.codec import checksum
from agent.errors import SpoolFull, StorageError

log = structlog.get_logger("phenorig.spool")


def frame_file_stem(frame_id: str) -> str:
    return frame_id.replace("/", "_").replace(":", "_")


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


class Spool:
    def __init__(self, root: Path, max_bytes: int):
        self.root = Path(root)
        self.max_bytes = int(max_bytes)
        self.root.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._index: dict[str, tuple[Path, int]] = {}  # frame_id -> (meta path, bytes)
        self._used = 0
        self.torn: list[str] = []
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
        return {"frames": len(self._index), "used_mb": round(self._used / 1e6, 3),
                "max_mb": round(self.max_bytes / 1e6, 3), "torn": len(self.torn)}

    def has_room(self, nbytes: int) -> bool:
        return self._used + nbytes <= self.max_bytes

    # -- writing ------------------------------------------------------------------------------
    def put(self, meta: dict[str, Any], payload: bytes) -> None:
        frame_id = meta["frame_id"]
        size = len(payload)
        with self._lock:
            if frame_id in self._index:
                return  # a re-captured step writes the same identity: keep the first complete copy
            if not self.has_room(size):
                raise SpoolFull(f"spool {self.root} full ({self._used / 1e6:.1f} of "
                                f"{self.max_bytes / 1e6:.1f} MB) waiting for host acknowledgements")
            run_dir = self.root / meta["run_id"]
            run_dir.mkdir(parents=True, exist_ok=True)
            stem = frame_file_stem(frame_id)
            meta = {**meta, "checksum": meta.get("checksum") or checksum(payload), "payload_bytes": size}
            try:
                _write_atomic(run_dir / f"{stem}.bin", payload)
                _write_atomic(run_dir / f"{stem}.json", json.dumps(meta).encode())
            except OSError as exc:
                raise StorageError(f"spool write failed for {frame_id}: {exc}") from exc
            self._index[frame_id] = (run_dir / f"{stem}.json", size)
            self._used += size

    def ack(self, frame_ids: list[str]) -> int:
        """Delete acknowledged frames; returns how many were removed."""
        removed = 0
        with self._lock:
            for fid in frame_ids:
                entry = self._index.pop(fid, None)
                if entry is None:
                    continue
                meta_path, size = entry
                for p in (meta_path, meta_path.with_suffix(".bin")):
                    try:
                        p.unlink()
                    except FileNotFoundError:
                        pass
                self._used -= size
                removed += 1
        return removed

    # -- reading ------------------------------------------------------------------------------
    def pending(self, run_id: str | None = None) -> Iterator[tuple[dict[str, Any], bytes]]:
        """Unacknowledged frames in capture order, verified against their checksum."""
        with self._lock:
            entries = sorted(self._index.items(), key=lambda kv: kv[1][0].name)
        for fid, (meta_path, _size) in entries:
            meta = self._read_verified(meta_path)
            if meta is None:
                continue
            if run_id is not None and meta.get("run_id") != run_id:
                continue
            yield meta, meta_path.with_suffix(".bin").read_bytes()

    def _read_verified(self, meta_path: Path) -> dict[str, Any] | None:
        try:
            meta = json.loads(meta_path.read_text())
            payload = meta_path.with_suffix(".bin").read_bytes()
        except (OSError, ValueError):
            return None
        if checksum(payload) != meta.get("checksum"):
            return None
        return meta

    def recover(self) -> list[str]:
        """Rebuild the index from disk; torn entries are moved aside and reported, never published."""
        self._index.clear()
        self._used = 0
        self.torn = []
        for path in sorted(self.root.glob("*/*")):
            if path.name.endswith(".tmp"):
                path.unlink(missing_ok=True)
                continue
            if path.suffix == ".bin" and not path.with_suffix(".json").exists():
                self._quarantine(path, "payload without metadata (write interrupted)")
            elif path.suffix == ".json":
                meta = self._read_verified(path)
                if meta is None:
                    self._quarantine(path, "payload does not match its checksum (torn write)")
                    continue
                size = path.with_suffix(".bin").stat().st_size
                self._index[meta["frame_id"]] = (path, size)
                self._used += size
        return self.torn

    def _quarantine(self, path: Path, why: str) -> None:
        bad = self.root / "_torn"
        bad.mkdir(exist_ok=True)
        for p in (path.with_suffix(".bin"), path.with_suffix(".json")):
            if p.exists():
                os.replace(p, bad / f"{p.parent.name}_{p.name}")
        self.torn.append(f"{path.parent.name}/{path.stem}: {why}")
        log.warning("torn spool entry quarantined", entry=f"{path.parent.name}/{path.stem}", why=why)
