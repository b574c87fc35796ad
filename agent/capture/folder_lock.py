"""One agent per spool and journal folder: an exclusive lock file holding the holder's pid.

Two agents on one spool/journal would both resume the same run and publish every frame twice, so the
second one is refused, naming the holder. The lock is a POSIX record lock (``fcntl.lockf``) on
``<folder>/.lock``: the kernel drops it when the holder dies (kill -9, power cut), so a lock file left
behind is *stale* by construction; the next agent takes it over and says so. POSIX locks belong to the
process, so one process may open the same folder twice (tests restart an agent in-process); the file
descriptor is kept open for the life of the process (closing any descriptor of the file would drop
the lock).
"""

from __future__ import annotations

import fcntl
import os
import threading
import time
from pathlib import Path

import structlog

from agent.errors import FolderLocked, StorageError

log = structlog.get_logger("phenorig.lock")

LOCK_NAME = ".lock"
_held: dict[Path, int] = {}  # folder -> open, locked descriptor of its lock file (this process)
_guard = threading.Lock()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _read_holder(fd: int) -> tuple[int | None, str]:
    """(pid, since) written by the holder; (None, "") if the file is empty or garbled."""
    try:
        raw = os.pread(fd, 256, 0).decode("ascii", "replace").split()
        return int(raw[0]), (raw[1] if len(raw) > 1 else "")
    except (OSError, ValueError, IndexError):
        return None, ""


def lock_folder(folder: Path, what: str) -> Path:
    """Hold ``folder`` for this process, or raise ``FolderLocked`` naming the holder's pid and the
    folder. ``what`` says what the folder is ("spool", "journal") for the message."""
    folder = Path(folder).resolve()
    with _guard:
        if folder in _held:
            return folder / LOCK_NAME
        path = folder / LOCK_NAME
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise StorageError(f"cannot create the {what} lock {path}: {exc}") from exc
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            pid, since = _read_holder(fd)
            os.close(fd)
            holder = f"pid {pid}" if pid else "another process"
            raise FolderLocked(
                f"{what} folder {folder} is in use by another agent ({holder}"
                f"{', since ' + since if since else ''}); stop it or give this agent its own folder"
            ) from None
        old_pid, _ = _read_holder(fd)
        if old_pid and old_pid != os.getpid():
            log.warning(
                "stale lock taken over (its holder is gone)",
                folder=str(folder),
                stale_pid=old_pid,
                still_running=_pid_alive(old_pid),
            )
        stamp = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()} {stamp}\n".encode(), 0)
            os.fsync(fd)
        except OSError as exc:  # the lock holds; only the note of who holds it is missing
            log.warning("cannot write the lock holder's pid", folder=str(folder), error=str(exc))
        _held[folder] = fd
        return path


def release_folder(folder: Path) -> None:
    """Give the folder up (the process keeps it until exit otherwise)."""
    with _guard:
        fd = _held.pop(Path(folder).resolve(), None)
        if fd is not None:
            try:
                os.ftruncate(fd, 0)
            except OSError:
                pass
            os.close(fd)


def lock_storage(spool_dir: Path, journal_dir: Path, rig_id: str) -> None:
    """Both folders of a rig's storage, before any device is opened (a second agent must not touch
    the hardware the first one is driving)."""
    for folder, what in ((Path(spool_dir) / rig_id, "spool"), (Path(journal_dir) / rig_id, "journal")):
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StorageError(f"cannot create the {what} folder {folder}: {exc}") from exc
        lock_folder(folder, what)
