"""Small file helpers shared by every module that writes to disk.

Writes are atomic (temp file in the same directory, fsync, ``os.replace``) so a crash or a
concurrent reader never sees half a file; hashes are streamed so large model files are fine.
``tempfile`` creates files 0600 and folders 0700; a written file gets the mode a plain ``open`` would
give (0666 minus the umask), or keeps the mode of the file it replaces.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
import tempfile
from pathlib import Path
from typing import Any

from models.errors import HullforgeError

__all__ = ["default_mode", "set_default_mode", "sha256_file", "write_json_atomic", "write_bytes_atomic",
           "check_outputs", "DuplicateKeyError", "unique_keys"]

_CHUNK = 1 << 20


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of the file's bytes, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(_CHUNK), b""):
            h.update(chunk)
    return h.hexdigest()


def _umask() -> int:
    """The process umask, read without changing it where Linux allows (os.umask is process-wide)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def default_mode(directory: bool = False) -> int:
    """The mode ``open()`` / ``mkdir()`` would give a new file / folder: 0666 / 0777 minus the umask."""
    return (0o777 if directory else 0o666) & ~_umask()


def set_default_mode(path: str | os.PathLike) -> None:
    """Give a file or folder made by ``tempfile`` (0600 / 0700) the usual mode before it is published."""
    os.chmod(path, default_mode(Path(path).is_dir()))


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` via a temp file in the same directory and ``os.replace``.

    The file gets the replaced file's mode, else 0666 minus the umask (not tempfile's 0600).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        mode = stat.S_IMODE(path.stat().st_mode)
    except OSError:
        mode = default_mode()
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            os.fchmod(fh.fileno(), mode)
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def write_json_atomic(path: str | os.PathLike, obj: Any, *, indent: int = 2) -> Path:
    """Serialise ``obj`` as UTF-8 JSON (sorted keys, trailing newline) and write it atomically.

    Serialisation happens before any file is touched, so an unserialisable object leaves no trace.
    """
    text = json.dumps(obj, indent=indent, sort_keys=True, ensure_ascii=False, allow_nan=False) + "\n"
    return write_bytes_atomic(path, text.encode("utf-8"))


def check_outputs(outputs: dict, inputs) -> None:
    """ValueError unless the output files (``{"--out": path, ...}``) are distinct from each other and from
    every input file: ``--out calib.txt`` or ``--out rig.json`` would replace an input with a result."""
    def same(a: Path, b: Path) -> bool:
        try:
            return a.resolve() == b.resolve() or (a.exists() and b.exists() and os.path.samefile(a, b))
        except OSError:
            return False

    seen: list[tuple[str, Path]] = []
    for flag, out in outputs.items():
        out = Path(out)
        for src in inputs:
            if same(out, Path(src)):
                raise HullforgeError(f"{flag} {out}: that is an input ({src}); choose another output path")
        for other, prev in seen:
            if same(out, prev):
                raise HullforgeError(f"{flag} {out}: the same file as {other}; choose two output paths")
        seen.append((flag, out))


class DuplicateKeyError(HullforgeError):
    """A JSON object names one key twice; ``args[0]`` is the key. Callers turn it into their file's error."""


def unique_keys(pairs: list) -> dict:
    """``json.loads`` object hook: a key given twice (a hand edit pasted in) is an error, not "the last one
    wins" as JSON parsers do silently."""
    out = {}
    for k, v in pairs:
        if k in out:
            raise DuplicateKeyError(k)
        out[k] = v
    return out
