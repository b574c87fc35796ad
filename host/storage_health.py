"""Whether a folder can store, why not, and a probe that tells when it can again.

The recorder treats storage errors (ENOSPC, EIO, EROFS, any ``OSError`` from writing) as a state: this
object holds it. ``fail`` records the first failure (with the errno's name); ``probe`` writes, fsyncs
and deletes a file of the size of what must fit, updating the reason when the cause changes (full,
then read-only); ``clear`` ends the state once a probe succeeded.
"""

from __future__ import annotations

import errno
import os
import threading
import time
from pathlib import Path

import structlog

log = structlog.get_logger("phenorig.recorder")

PROBE_NAME = ".storage-probe"


def describe(exc: OSError, where: str) -> str:
    """``<where>: [ENOSPC] No space left on device``."""
    name = errno.errorcode.get(exc.errno or 0, "OSError")
    return f"{where}: [{name}] {exc.strerror or exc}"


class StorageHealth:
    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.error: str | None = None  # why the folder cannot store, while it cannot
        self.since_ns: int | None = None
        self.failures = 0  # how many times it became unusable
        self._lock = threading.Lock()

    @property
    def ok(self) -> bool:
        return self.error is None

    def fail(self, exc: OSError, where: str) -> bool:
        """Enter the failed state; True only for the first failure (the caller acts once)."""
        with self._lock:  # a recorder's frame and event threads can both meet it
            if self.error is not None:
                return False
            self.error = describe(exc, where)
            self.since_ns = time.time_ns()
            self.failures += 1
            return True

    def probe(self, nbytes: int) -> bool:
        """Can ``nbytes`` be written and fsynced now? A new cause of failure replaces the old reason."""
        path = self.folder / PROBE_NAME
        try:
            with open(path, "wb") as fh:
                fh.write(b"\0" * nbytes)
                fh.flush()
                os.fsync(fh.fileno())
            return True
        except OSError as exc:
            reason = describe(exc, "probing the folder")
            if reason != self.error:
                log.warning("storage still unusable", out=str(self.folder), reason=reason)
                self.error = reason
            return False
        finally:
            try:
                path.unlink(missing_ok=True)
            except OSError:
                pass  # read-only: there is nothing to remove either

    def clear(self) -> str | None:
        """Back to usable; returns what the failure was."""
        with self._lock:
            was, self.error, self.since_ns = self.error, None, None
            return was

    def free_bytes(self) -> int | None:
        try:
            st = os.statvfs(self.folder)
        except OSError:
            return None
        return st.f_bavail * st.f_frsize
