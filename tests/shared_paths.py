"""Where the shared reference data lives, and a skip marker for tests that need it.

``HULLFORGE_SHARED`` overrides the default ``<repo>/../shared``; a fresh clone without it skips those
tests with the reason instead of failing.
"""

import os
from pathlib import Path

import pytest

SHARED = Path(os.environ.get("HULLFORGE_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))


def requires_shared(subpath: str):
    """pytest skip marker: skip unless ``SHARED / subpath`` exists."""
    path = SHARED / subpath
    reason = f"shared data not found: {path} (set HULLFORGE_SHARED)"
    return pytest.mark.skipif(not path.exists(), reason=reason)
