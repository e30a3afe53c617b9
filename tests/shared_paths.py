"""Where the shared reference data lives (``models.paths.shared_root``), and a skip marker for it."""

import pytest

from models.paths import shared_root

SHARED = shared_root()


def requires_shared(subpath: str):
    """pytest skip marker: skip unless ``SHARED / subpath`` exists."""
    path = SHARED / subpath
    reason = f"shared data not found: {path} (set HULLFORGE_SHARED)"
    return pytest.mark.skipif(not path.exists(), reason=reason)
