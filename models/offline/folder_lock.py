"""An exclusive lock on a folder: one writer at a time (dataset builds; usable for artifact versions).

``fcntl.flock`` on ``<folder>/.lock``: the kernel drops the lock when the holder dies, however it dies, so
a lock file left by a dead holder is simply taken over (its note is logged). The holder's pid, host,
start time and purpose are written into the file so a refused writer can say who holds it. The file
descriptor is not inherited by spawned processes (Python's default), so only the holder's own process
keeps the lock. POSIX only (flock); on NFS flock may be local to each client.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import fcntl
import json
import logging
import os
import socket
import stat
from pathlib import Path

from models.errors import HullforgeError

log = logging.getLogger(__name__)

__all__ = ["FolderLockedError", "folder_lock", "LOCK_NAME"]

LOCK_NAME = ".lock"


class FolderLockedError(HullforgeError, RuntimeError):
    """Another live process holds the folder's lock; the message names it."""


def _holder(text: str) -> str:
    try:
        d = json.loads(text)
        return f"pid {d.get('pid')} on {d.get('host')} since {d.get('since')} ({d.get('purpose')})"
    except (ValueError, RecursionError, AttributeError):   # not JSON, or not an object
        return "an unknown holder"


@contextlib.contextmanager
def folder_lock(folder, purpose: str):
    """Hold ``folder``'s lock for the ``with`` block or raise ``FolderLockedError`` naming the holder."""
    path = Path(folder) / LOCK_NAME
    try:        # never through a symlink (or a hard link): the note below truncates the file it opens
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW, 0o644)
    except OSError as exc:
        if exc.errno != errno.ELOOP:
            raise
        raise FolderLockedError(f"{folder}: lock file {path} is a symbolic link; refusing to write through it "
                                "(remove it)") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
        os.close(fd)
        raise FolderLockedError(f"{folder}: lock file {path} is not a plain file of its own (a hard link or a "
                                "special file); refusing to write to it (remove it)")
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            note = os.pread(fd, 4096, 0).decode("utf-8", "replace")
            raise FolderLockedError(f"{folder}: locked by {_holder(note)}; wait for it to finish "
                                    f"or choose another folder (lock file {path})") from None
        old = os.pread(fd, 4096, 0).decode("utf-8", "replace")
        if old.strip():
            log.info("%s: taking over a stale lock left by %s", folder, _holder(old))
        note = json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "purpose": purpose,
                           "since": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")})
        os.ftruncate(fd, 0)
        os.pwrite(fd, note.encode() + b"\n", 0)
        try:
            yield path
        finally:
            os.ftruncate(fd, 0)  # released: an empty file means nobody holds it
    finally:
        os.close(fd)  # closing drops the flock
