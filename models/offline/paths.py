"""Where the project's shared reference data lives (CMU BVH files, real camera calibrations, captures).

One place for the lookup, so it works from a checkout, an installed package or any working folder:
``$HULLFORGE_SHARED`` if set; else the first existing ``shared/`` beside the working folder or beside the
checkout this package was imported from. The result may not exist: callers that need it say so.
"""

from __future__ import annotations

import os
from pathlib import Path


def shared_root() -> Path:
    env = os.environ.get("HULLFORGE_SHARED")
    if env:
        return Path(env)
    checkout = Path(__file__).resolve().parents[2]
    candidates = (Path.cwd().parent / "shared", checkout.parent / "shared")
    for c in candidates:
        if c.is_dir():
            return c
    return candidates[0]
