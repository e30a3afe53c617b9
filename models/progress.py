"""Progress bars for long work (tqdm, with rate and ETA), quiet when nobody is watching.

A bar is shown only on a terminal and only while logging lets INFO through (the CLI's ``-q`` sets the
level to ERROR), so logs and CI output stay clean without every caller passing a flag.
"""

from __future__ import annotations

import logging
import sys


def progress(iterable=None, *, total: int | None = None, desc: str = "", unit: str = "it"):
    """A tqdm bar over ``iterable`` (or a manual bar of ``total`` steps, ``.update(n)``)."""
    from tqdm.auto import tqdm

    quiet = not sys.stderr.isatty() or logging.getLogger().getEffectiveLevel() > logging.WARNING
    return tqdm(iterable, total=total, desc=desc, unit=unit, disable=quiet, leave=False, dynamic_ncols=True)
