"""Names that become paths: one check, one way to join them under a root.

A dataset, shard, artifact, version or report name read from a config, manifest or card is untrusted:
``..`` or ``a/b`` or a symlink would send a write (or a read) outside its folder. ``check_name`` accepts
only a safe single path component; ``path_under`` joins parts under a root and refuses any result that
resolves (symlinks included) outside that root.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from models.errors import HullforgeError

__all__ = ["UnsafeNameError", "PathEscapeError", "check_name", "path_under", "MAX_NAME_LEN"]

MAX_NAME_LEN = 128

# Conservative: letters, digits, '_', '-', '.', '+'; must start with a letter or digit (so never '.', '..',
# a hidden file or an option-looking '-x').
_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]*")


class UnsafeNameError(HullforgeError):
    """A name is not a safe single path component (a ``ValueError``: callers reporting bad input catch it)."""


class PathEscapeError(UnsafeNameError):
    """A joined path resolves outside its root."""


def check_name(kind: str, name: object) -> str:
    """Return ``name`` if it is a safe single path component, else raise ``UnsafeNameError``.

    ``kind`` says what the name is for ("dataset name", "shard", ...) so the error names the field.
    """
    if not isinstance(name, str):
        raise UnsafeNameError(f"{kind}: expected a string, got {type(name).__name__}")
    if not name:
        raise UnsafeNameError(f"{kind}: empty name")
    if len(name) > MAX_NAME_LEN:
        raise UnsafeNameError(f"{kind}: name longer than {MAX_NAME_LEN} characters")
    if not _NAME_RE.fullmatch(name) or ".." in name:
        raise UnsafeNameError(
            f"{kind}: {name!r} is not a safe name (expected letters, digits, '_', '-', '.', '+', "
            "starting with a letter or digit, no '/', no '..')"
        )
    return name


def path_under(root: str | os.PathLike, *parts: str | os.PathLike) -> Path:
    """``root / parts...``, refused (``PathEscapeError``) if it resolves outside ``root``.

    Symlinks in existing components are followed by ``resolve``, so a link pointing out of the root is
    refused too. The parts are not required to be single components (``"a/b"`` is fine if it stays
    inside); validate names with ``check_name`` first when they come from untrusted input.
    """
    root_resolved = Path(root).resolve()
    candidate = Path(root).joinpath(*parts)
    resolved = candidate.resolve()
    if resolved != root_resolved and root_resolved not in resolved.parents:
        raise PathEscapeError(f"path {os.fspath(candidate)!r} resolves outside {os.fspath(root_resolved)!r}")
    return resolved
