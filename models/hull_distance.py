"""How far points lie outside a visual hull: the skeleton fit's containment term.

The hull contains the body whenever the silhouettes do (carving only removes space no camera sees the
person in), so a fitted joint outside it is wrong for certain; the mean-shift part centres that drive
the fit can still put one there (a mislabelled wrist, a foot under the floor). The distance of a point
to the nearest voxel centre, less ``tolerance`` (default: the voxel's half-diagonal, so every point
inside an occupied voxel, and one voxel's slack beyond the surface, costs nothing), is continuous in the
point, so the Levenberg-Marquardt fit's finite-difference Jacobian sees it; a KD-tree on the voxel
centres answers it (scipy: one tree per frame, ~5 ms for 20k voxels, then ~1 us a point).

Measured on the CMU default's test split (240 frames; see the README): joints after
the fit 86.5 -> 83.7 mm with the true orientation and 96.8 -> 92.4 mm with the predicted one, fitted
joints inside the hull 71 -> 97 %.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["HullDistance"]


class HullDistance:
    """``d(points)``: (..., 3) metres -> (...,) metres outside the hull (0 inside)."""

    def __init__(self, hull, tolerance: float | None = None):
        centres = np.asarray(hull.centres(), dtype=np.float64)
        if len(centres) == 0:
            raise ValueError("HullDistance: the hull has no voxels")
        self.tolerance = float(np.sqrt(3.0) / 2.0 * hull.size if tolerance is None else tolerance)
        if not (np.isfinite(self.tolerance) and self.tolerance >= 0):
            raise ValueError(f"HullDistance: tolerance must be a finite distance >= 0, got {tolerance!r}")
        # unbalanced, non-compact: builds ~2x faster, exact all the same (as datagen.frame.labels)
        self._tree = cKDTree(centres, leafsize=32, balanced_tree=False, compact_nodes=False)

    def __call__(self, points) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        d, _ = self._tree.query(p.reshape(-1, 3), k=1)
        return np.maximum(d - self.tolerance, 0.0).reshape(p.shape[:-1])
