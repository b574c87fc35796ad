"""agent.fsutil: the one atomic write (tmp beside the file, fsync, rename, fsync the folder)."""

from __future__ import annotations

import os
import stat

import pytest

from agent import fsutil
from agent.fsutil import atomic_write, fsync_dir


def test_writes_bytes_and_text_and_replaces(tmp_path):
    target = tmp_path / "state.json"
    atomic_write(target, b"\x00\x01old")
    assert target.read_bytes() == b"\x00\x01old"
    atomic_write(target, "neu: äöü\n")
    assert target.read_text(encoding="utf-8") == "neu: äöü\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.json"]  # no temporary left


def test_fsyncs_the_file_and_the_folder(tmp_path, monkeypatch):
    synced: list[bool] = []
    real = os.fsync

    def counting(fd):
        synced.append(stat.S_ISDIR(os.fstat(fd).st_mode))
        real(fd)

    monkeypatch.setattr(fsutil.os, "fsync", counting)
    atomic_write(tmp_path / "a", b"x")
    assert synced == [False, True]  # the file's data, then the folder's entry
    synced.clear()
    atomic_write(tmp_path / "b", b"x", fsync=False)
    assert synced == []
    fsync_dir(tmp_path)
    fsync_dir(tmp_path / "missing")  # best effort: nothing raised
    assert synced == [True]


def test_secret_mode(tmp_path):
    target = tmp_path / "token"
    atomic_write(target, "s3cret\n", mode=0o600)
    assert stat.S_IMODE(target.stat().st_mode) == 0o600


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "frame.png"
    atomic_write(target, b"old")

    def full_disk(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(fsutil.os, "replace", full_disk)
    with pytest.raises(OSError, match="No space"):
        atomic_write(target, b"new")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frame.png"]
    with pytest.raises(OSError):
        atomic_write(tmp_path / "no" / "folder", b"x")
