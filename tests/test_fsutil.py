"""common.fsutil.atomic_write: whole new contents or the old ones, never a torn file or a stray temp file."""
from __future__ import annotations

import os

import pytest

from common import fsutil


def test_atomic_write_bytes_text_and_writer(tmp_path, monkeypatch):
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(fsutil.os, "fsync", lambda fd: (synced.append(fd), real_fsync(fd)))
    target = tmp_path / "sub" / "file.bin"
    assert fsutil.atomic_write(target, b"one") == target and target.read_bytes() == b"one"
    assert len(synced) == 2                                   # the file, then its folder
    fsutil.atomic_write(target, "two")
    fsutil.atomic_write(target, lambda fh: fh.write(b"three"))
    assert target.read_bytes() == b"three"
    assert sorted(p.name for p in target.parent.iterdir()) == ["file.bin"]


def test_a_failed_write_leaves_the_old_contents_and_no_temp_file(tmp_path):
    target = tmp_path / "checkpoint.pt"
    fsutil.atomic_write(target, b"good")

    def half_then_fail(fh):
        fh.write(b"ha")
        raise RuntimeError("disk full")
    with pytest.raises(RuntimeError):
        fsutil.atomic_write(target, half_then_fail)
    assert target.read_bytes() == b"good"
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]
