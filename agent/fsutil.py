"""Durable file writes: the one ``atomic_write`` and ``fsync_dir`` of agent and host.

``atomic_write(path, data)`` writes a temporary file beside ``path`` (same folder, so the rename is
atomic on every POSIX file system), flushes and fsyncs it, renames it over ``path`` with ``os.replace``
and fsyncs the folder so the rename itself survives a power cut. A reader sees the old file or the new
one, never half of one; a failed write removes its temporary file (a full disk is not filled further)
and raises the ``OSError``. The temporary name ends in ``.tmp`` (the spool sets such leftovers aside
after a power cut) and is unique, so two writers of one path never share it.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path


def fsync_dir(path: str | os.PathLike[str], *, strict: bool = False) -> None:
    """Make a folder's entries (a new file, a rename) durable. Best effort: a file system that cannot
    fsync a folder (some network and Windows ones) is left as it is, unless ``strict`` (the spool's
    frame names must be durable before the frame is reported stored), which raises the ``OSError``."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        if strict:
            raise
        return
    try:
        os.fsync(fd)
    except OSError:
        if strict:
            raise
    finally:
        os.close(fd)


def atomic_write(
    path: str | os.PathLike[str], data: bytes | str, *, fsync: bool = True, mode: int = 0o666
) -> None:
    """Replace ``path`` with ``data`` (str is written as UTF-8) atomically; see the module doc.
    ``fsync=False`` keeps the atomic rename but skips both fsyncs (scratch files only). ``mode``: the
    new file's permissions before the umask (0o600 for a secret)."""
    path = Path(path)
    payload = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    tmp = path.with_name(f"{path.name}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(payload)
            fh.flush()
            if fsync:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if fsync:
        fsync_dir(path.parent)
