"""How far points lie outside a visual hull: the skeleton fit's containment term.

The hull contains the body whenever the silhouettes do (carving only removes space no camera sees the
person in), so a fitted joint outside it is wrong for certain; the mean-shift part centres that drive
the fit can still put one there (a mislabelled wrist, a foot under the floor). The distance of a point
to the nearest voxel centre, less ``tolerance`` (default: the voxel's half-diagonal, so every point
inside an occupied voxel, and one voxel's slack beyond the surface, costs nothing), is continuous in the
point, so the Levenberg-Marquardt fit's finite-difference Jacobian sees it. The compiled fit evaluates it
through ``lookup()`` (buckets of surface voxels, ``_distance_kernels.hull_outside``); scipy's KD-tree over
every voxel centre (``__call__``) is the reference path's, and the two agree to 1e-12 (tested).

Measured on the CMU default's test split (240 frames, ``hullforge evaluate``; see the README): joints after
the fit 86.5 -> 82.2 mm with the true orientation and 96.8 -> 92.5 mm with the predicted one, fitted joints
inside the hull 71 -> 87 %.
"""

from __future__ import annotations

import numpy as np

__all__ = ["EMPTY_LOOKUP", "HullDistance"]

#: Bucket edge of the compiled lookup, in voxels (6 cm at 15 mm: a joint outside the hull is mostly
#: within a few buckets of its surface), and how far beyond the hull's box the buckets reach.
BUCKET_CELLS = 4
MARGIN_M = 0.5


class HullDistance:
    """``d(points)``: (..., 3) metres -> (...,) metres outside the hull (0 inside)."""

    def __init__(self, hull, tolerance: float | None = None):
        if len(hull) == 0:
            raise ValueError("HullDistance: the hull has no voxels")
        self.tolerance = float(np.sqrt(3.0) / 2.0 * hull.size if tolerance is None else tolerance)
        if not (np.isfinite(self.tolerance) and self.tolerance >= 0):
            raise ValueError(f"HullDistance: tolerance must be a finite distance >= 0, got {tolerance!r}")
        self._hull = hull
        self._tree = self._lookup = None

    def __call__(self, points) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        if self._tree is None:  # unbalanced, non-compact: builds ~2x faster, exact all the same
            from scipy.spatial import cKDTree  # scipy.spatial's import: ~0.3 s CPU, the compiled path needs none

            self._tree = cKDTree(np.asarray(self._hull.centres(), dtype=np.float64), leafsize=32,
                                 balanced_tree=False, compact_nodes=False)
        d, _ = self._tree.query(p.reshape(-1, 3), k=1)
        return np.maximum(d - self.tolerance, 0.0).reshape(p.shape[:-1])

    def compiled(self, points) -> np.ndarray:
        """The same through ``_distance_kernels.hull_outside`` (what the compiled fit evaluates)."""
        from models._jit import kernels

        hull_outside = kernels("models.hull._distance_kernels").hull_outside

        p = np.asarray(points, dtype=np.float64)
        occ, pts, starts, shape, geom = self.lookup()
        out = np.array([hull_outside(x, y, z, occ, pts, starts, shape, geom) for x, y, z in p.reshape(-1, 3)])
        return out.reshape(p.shape[:-1])

    def lookup(self) -> tuple:
        """The same distance as arrays for compiled code (``_distance_kernels.hull_outside``): (occupancy
        (X, Y, Z) uint8 of the hull's box, surface voxel centres (S, 3) sorted by bucket, bucket starts
        (nb + 1,) int64, bucket grid shape (3,) int64, geometry (11,) float64 = [voxel size, tolerance,
        bucket edge, bucket grid origin (3), occupancy origin (3), 0, 0]).

        Why not the KD-tree: numba cannot call scipy's, and the fit's residuals run inside one compiled
        solver. An inside point (its cell occupied) is 0; an outside one is nearest to a surface voxel (one
        with an empty face neighbour), found by searching buckets of ``BUCKET_CELLS`` voxels ring by ring
        over the hull's box grown by ``MARGIN_M`` (points beyond it are searched from its rim)."""
        if self._lookup is None:
            from models._jit import kernels

            hull_lookup = kernels("models.hull._distance_kernels").hull_lookup

            h = self._hull
            self._lookup = hull_lookup(np.ascontiguousarray(h.ijk, dtype=np.int64),
                                       np.asarray(h.origin, dtype=np.float64), float(h.size), self.tolerance,
                                       BUCKET_CELLS, MARGIN_M)
        return self._lookup


#: A lookup of no hull: the compiled solver's arguments when a stage has no containment term.
EMPTY_LOOKUP = (np.zeros((1, 1, 1), np.uint8), np.zeros((0, 3)), np.zeros(2, np.int64), np.ones(3, np.int64),
                np.zeros(11))
