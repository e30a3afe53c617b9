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


def _open_lock(folder, path: Path) -> tuple[int, bool]:
    """(descriptor, created by this call) of the lock file, never through a symlink or a hard link."""
    flags = os.O_RDWR | os.O_CLOEXEC | os.O_NOFOLLOW
    for _ in range(100):
        try:
            try:
                return os.open(path, flags | os.O_CREAT | os.O_EXCL, 0o644), True
            except FileExistsError:
                return os.open(path, flags), False
        except FileNotFoundError:
            continue                   # removed by its releasing holder in between: create it
        except OSError as exc:
            if exc.errno != errno.ELOOP:
                raise
            raise FolderLockedError(f"{folder}: lock file {path} is a symbolic link; refusing to write through "
                                    "it (remove it)") from None
    raise FolderLockedError(f"{folder}: lock file {path} keeps disappearing; another process is removing it")


def _same_file(path: Path, fd: int) -> bool:
    try:
        a, b = os.stat(path, follow_symlinks=False), os.fstat(fd)
    except FileNotFoundError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


@contextlib.contextmanager
def folder_lock(folder, purpose: str):
    """Hold ``folder``'s lock for the ``with`` block or raise ``FolderLockedError`` naming the holder.

    A lock file this call created is removed again on release (a refused or finished build leaves no
    ``.lock`` behind); one that was there is kept, emptied. Removal happens while the lock is held, and a
    taker checks after locking that the path still names the file it locked (else it retries), so two
    holders never lock different files of one name."""
    path = Path(folder) / LOCK_NAME
    for _ in range(100):
        fd, created = _open_lock(folder, path)
        st = os.fstat(fd)
        if st.st_nlink == 0:           # removed by its releasing holder since we opened it
            os.close(fd)
            continue
        if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
            os.close(fd)
            raise FolderLockedError(f"{folder}: lock file {path} is not a plain file of its own (a hard link or "
                                    "a special file); refusing to write to it (remove it)")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            note = os.pread(fd, 4096, 0).decode("utf-8", "replace")
            os.close(fd)
            raise FolderLockedError(f"{folder}: locked by {_holder(note)}; wait for it to finish "
                                    f"or choose another folder (lock file {path})") from None
        except BaseException:
            os.close(fd)
            raise
        if _same_file(path, fd):
            break
        os.close(fd)                   # locked a file its holder had just removed: take the new one
    else:
        raise FolderLockedError(f"{folder}: lock file {path} keeps being replaced; another process is "
                                "removing it")
    try:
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
            if created and _same_file(path, fd):
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()
    finally:
        os.close(fd)  # closing drops the flock
