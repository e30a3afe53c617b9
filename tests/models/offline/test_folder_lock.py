"""One writer per folder: a second holder is refused naming the first; a dead holder's lock is taken over."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import pytest

from models.offline.folder_lock import LOCK_NAME, FolderLockedError, folder_lock

HOLD = """
import sys, time
from models.offline.folder_lock import folder_lock
with folder_lock(sys.argv[1], "test holder"):
    print("held", flush=True)
    time.sleep(60)
"""


def _holder(folder):
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], stdout=subprocess.PIPE, text=True,
                         env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)))
    assert p.stdout.readline().strip() == "held"
    return p


def test_second_holder_is_refused_naming_the_first(tmp_path):
    p = _holder(tmp_path)
    try:
        with pytest.raises(FolderLockedError, match=rf"locked by pid {p.pid} on .* \(test holder\)"):
            with folder_lock(tmp_path, "second"):
                pass
    finally:
        p.kill()
        p.wait()


def test_dead_holders_lock_is_taken_over(tmp_path):
    p = _holder(tmp_path)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    note = json.loads((tmp_path / LOCK_NAME).read_text())
    assert note["pid"] == p.pid  # the dead holder's note is still there...
    with folder_lock(tmp_path, "after"):  # ...but the kernel released its flock
        assert json.loads((tmp_path / LOCK_NAME).read_text())["pid"] == os.getpid()
    assert (tmp_path / LOCK_NAME).read_text() == ""


def test_lock_is_exclusive_within_a_process_and_released_after(tmp_path):
    with folder_lock(tmp_path, "first"):
        with pytest.raises(FolderLockedError, match=f"pid {os.getpid()}"):
            with folder_lock(tmp_path, "second"):
                pass
    with folder_lock(tmp_path, "third"):  # released on exit: free again
        pass


def test_a_lock_file_that_links_elsewhere_is_refused_and_its_target_kept(tmp_path):
    """Taking the lock truncates the lock file: a planted ``.lock`` symlink (or hard link) to a file outside
    the folder used to wipe that file."""
    outside = tmp_path / "precious.txt"
    outside.write_text("keep me\n")
    for kind in ("symlink", "hardlink"):
        folder = tmp_path / kind
        folder.mkdir()
        (os.symlink if kind == "symlink" else os.link)(outside, folder / LOCK_NAME)
        with pytest.raises(FolderLockedError, match=r"lock file .*\.lock is (a symbolic link|not a plain file)"):
            with folder_lock(folder, "test"):
                pass
        assert outside.read_text() == "keep me\n"
    with folder_lock(tmp_path / "symlink" / "..", "test"):     # a plain lock file is still fine
        pass


def test_a_lock_file_this_holder_created_is_removed_and_an_old_one_kept(tmp_path):
    new, old = tmp_path / "new", tmp_path / "old"
    new.mkdir()
    old.mkdir()
    (old / LOCK_NAME).write_text('{"pid": 1}')
    with folder_lock(new, "a"):
        assert (new / LOCK_NAME).is_file()
    assert list(new.iterdir()) == []
    with pytest.raises(ValueError, match="refused inside"):
        with folder_lock(new, "b"):
            raise ValueError("refused inside")      # a refused build leaves no .lock either
    assert list(new.iterdir()) == []
    with folder_lock(old, "c"):
        pass
    assert (old / LOCK_NAME).read_text() == ""


def test_a_holder_that_locked_a_removed_file_takes_the_new_one(tmp_path, monkeypatch):
    """The releasing holder removes the file while it holds the lock; a taker that opened the old file
    just before then locks a file no longer at the path, and must retry on the new one."""
    import models.offline.folder_lock as fl

    real_open = fl._open_lock
    calls = []

    def open_then_replace(folder, path):
        fd, created = real_open(folder, path)
        calls.append(fd)
        if len(calls) == 1:                      # the old file goes away after we opened it
            path.unlink()
            path.write_text("")
        return fd, created

    monkeypatch.setattr(fl, "_open_lock", open_then_replace)
    with folder_lock(tmp_path, "retry") as p:
        assert len(calls) == 2
        assert json.loads(p.read_text())["purpose"] == "retry"


def test_a_lock_taken_on_a_file_replaced_meanwhile_is_retried(tmp_path, monkeypatch):
    import models.offline.folder_lock as fl

    real_flock = fl.fcntl.flock
    calls = []

    def flock_then_replace(fd, op):
        real_flock(fd, op)
        calls.append(fd)
        if len(calls) == 1:                      # the path now names another file than the one locked
            (tmp_path / LOCK_NAME).unlink()
            (tmp_path / LOCK_NAME).write_text("")

    monkeypatch.setattr(fl.fcntl, "flock", flock_then_replace)
    with folder_lock(tmp_path, "retry") as p:
        assert len(calls) == 2 and json.loads(p.read_text())["purpose"] == "retry"
