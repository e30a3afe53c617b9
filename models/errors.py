"""The project's error base: every error a user can fix by changing an input (a file, a config, a flag).

``HullforgeError`` is a ``ValueError`` so callers that catch ``ValueError`` keep working; the CLI turns
any of them into ``hullforge: error: <one line>`` and exit code 2.
"""

from __future__ import annotations

__all__ = ["HullforgeError", "RigError"]


class HullforgeError(ValueError):
    """Bad input: the message is one line naming the file, the field and what was expected."""


class RigError(HullforgeError):
    """A camera or rig file that cannot be used: names the file, the camera and the field."""
