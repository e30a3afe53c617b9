"""Where the shared reference data lives for the tests, and a skip marker for it.

``models.offline.paths.shared_root()`` (``$HULLFORGE_SHARED``, else ``../shared``) when that folder exists; else
the small real subset vendored in ``tests/data`` (same relative paths, provenance in its README). In the
fallback case ``HULLFORGE_SHARED`` is pointed at ``tests/data`` too, so library code that resolves
shared files itself (``models.offline.camera_rigs.load_h36m()``, ``motions.source = "auto"``) and subprocesses
see the same files. ``conftest.py`` imports this module first, before any test module.
"""

import os
from pathlib import Path

import pytest

from models.offline.paths import shared_root

VENDORED = Path(__file__).resolve().parent / "data"
#: The repository checkout the tests run from (subprocesses start here).
REPO = Path(__file__).resolve().parents[1]


def _resolve() -> tuple[Path, bool]:
    root = shared_root()
    if root.is_dir():
        return root, False
    os.environ["HULLFORGE_SHARED"] = str(VENDORED)
    return VENDORED, True


SHARED, USING_VENDORED = _resolve()


def requires_shared(subpath: str):
    """pytest skip marker: skip unless ``SHARED / subpath`` exists."""
    path = SHARED / subpath
    reason = f"shared data not found: {path} (set HULLFORGE_SHARED)"
    return pytest.mark.skipif(not path.exists(), reason=reason)
