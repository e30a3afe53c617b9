"""Sparse voxel grid: the visual hull as integer cell indices on a regular lattice.

Integer indices (not float centres) are what we store in datasets: exact, compact (int32) and
trivially hashable; centres are recomputed on demand.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class VoxelGrid:
    """Occupied cells of a regular grid.

    origin: (3,) float64, metres, world frame — the low corner of cell (0, 0, 0).
    size: float, metres — edge length of one cubic cell.
    ijk: (N, 3) int32 — cell indices; cell (i, j, k) spans origin + [i, i+1) * size (etc.).
    """

    origin: np.ndarray
    size: float
    ijk: np.ndarray

    def __post_init__(self):
        origin = np.asarray(self.origin, dtype=np.float64).reshape(-1)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise ValueError(f"VoxelGrid: field 'origin' must be 3 finite numbers, got {self.origin!r}")
        size = float(self.size)
        if not np.isfinite(size) or size <= 0:
            raise ValueError(f"VoxelGrid: field 'size' must be a positive number of metres, "
                             f"got {self.size!r}")
        ijk = np.asarray(self.ijk)
        if ijk.size == 0:
            ijk = np.zeros((0, 3), dtype=np.int32)
        if ijk.ndim != 2 or ijk.shape[1] != 3:
            raise ValueError(f"VoxelGrid: field 'ijk' must have shape (N, 3), got {ijk.shape}")
        if not np.issubdtype(ijk.dtype, np.integer):
            raise ValueError(f"VoxelGrid: field 'ijk' must be integer, got {ijk.dtype}")
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "ijk", ijk.astype(np.int32, copy=False))

    def __len__(self) -> int:
        return int(self.ijk.shape[0])

    def centres(self) -> np.ndarray:
        """(N, 3) float64 cell centres, metres, world frame."""
        return self.origin + (self.ijk.astype(np.float64) + 0.5) * self.size

    @property
    def volume(self) -> float:
        """Occupied volume in cubic metres."""
        return len(self) * self.size**3

    def sorted(self) -> VoxelGrid:
        """Same cells in lexicographic (i, j, k) order — a canonical order for comparisons and storage."""
        if len(self) == 0:
            return self
        rel = self.ijk.astype(np.int64) - self.ijk.min(axis=0)
        span = rel.max(axis=0) + 1
        if np.prod(span.astype(np.float64)) < 2.0**62:  # one int64 key, same order as the lexsort
            order = np.argsort((rel[:, 0] * span[1] + rel[:, 1]) * span[2] + rel[:, 2], kind="stable")
        else:
            order = np.lexsort((self.ijk[:, 2], self.ijk[:, 1], self.ijk[:, 0]))
        return VoxelGrid(self.origin, self.size, self.ijk[order])

    def to_dense(self, shape=None) -> np.ndarray:
        """(I, J, K) bool occupancy; ``shape`` defaults to max index + 1 per axis."""
        if shape is None:
            shape = tuple(int(s) for s in (self.ijk.max(axis=0) + 1)) if len(self) else (0, 0, 0)
        occ = np.zeros(shape, dtype=bool)
        if len(self):
            occ[self.ijk[:, 0], self.ijk[:, 1], self.ijk[:, 2]] = True
        return occ
