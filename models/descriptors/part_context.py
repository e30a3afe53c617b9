"""Context features of the part forest's second stage: each sampled voxel's first-stage part probabilities
and their means over the boxes around it and above and below it (auto-context, Tu & Bai 2010).

Why: the first stage labels each voxel alone, and a wrist is a few voxels between a forearm and a hand.
The second stage sees the first stage's labels around each voxel (a wrist voxel has forearm on one side,
hand on the other), which the shape context, binned over the whole body, does not resolve.

Why a grid: the probabilities of the frame's sampled voxels (``DescriptorConfig.n_samples`` of them, in
metres) are summed into cubic cells of ``cell`` metres, box-filtered (``scipy.ndimage.uniform_filter``) with
the sample count alongside, and read back at each voxel's cell and at cells above and below it: the mean
probability of each part in the box, and the box's share of the samples. Pair lists of the samples within
15-20 cm (``scipy.spatial.cKDTree``) give the same means but cost ~10x more (~300k pairs a frame). The
features depend on neither the yaw (boxes are axis-aligned, offsets are vertical) nor the order of the
samples beyond float summation, which is fixed by the sample order.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np

__all__ = ["ContextConfig", "context_features"]


@dataclass(frozen=True)
class ContextConfig:
    """Settings of the context features; they travel in a trained classifier (``context_config_``).

    cell: grid cell edge, metres. sizes: box edges, in cells, whose means are read at the voxel's own cell.
    offsets: vertical offsets, in cells, at which the first box (``sizes[0]``) is also read.
    """

    cell: float = 0.045
    sizes: tuple[int, ...] = (3, 7)
    offsets: tuple[int, ...] = (-4, -2, 2, 4)

    def __post_init__(self):
        if isinstance(self.cell, bool) or not isinstance(self.cell, int | float) or not 0.005 <= self.cell <= 0.5:
            raise ValueError(f"ContextConfig: field 'cell' must be metres in [0.005, 0.5], got {self.cell!r}")
        object.__setattr__(self, "sizes", tuple(self.sizes))
        object.__setattr__(self, "offsets", tuple(self.offsets))
        if not self.sizes or any(isinstance(s, bool) or not isinstance(s, int | np.integer) or not 1 <= s <= 15
                                 for s in self.sizes):
            raise ValueError(f"ContextConfig: field 'sizes' must be box edges in 1..15 cells, got {self.sizes!r}")
        if any(isinstance(o, bool) or not isinstance(o, int | np.integer) or abs(o) > 15 for o in self.offsets):
            raise ValueError(f"ContextConfig: field 'offsets' must be integers in -15..15 cells, got {self.offsets!r}")

    def dim(self, n_parts: int, n_extra: int) -> int:
        """Columns of ``context_features`` for ``n_parts`` probabilities and ``n_extra`` appended columns."""
        return n_parts + (n_parts + 1) * (len(self.sizes) + len(self.offsets)) + n_extra

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> ContextConfig:
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"ContextConfig: unknown field(s) {sorted(unknown)}")
        return cls(**d)


def context_features(proba, points, extra=None, config: ContextConfig = ContextConfig()) -> np.ndarray:
    """(n, config.dim(P, E)) float32: [proba | per box: mean proba, sample share | extra] of the sampled voxels.

    proba: (n, P) first-stage probabilities; points: (n, 3) their centres, metres, Z up; extra: (n, E)
    columns appended as they are (the voxels' geodesic features), or None.
    """
    p = np.asarray(proba, dtype=np.float32)
    pts = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or pts.shape != (len(p), 3) or len(p) == 0:
        raise ValueError(f"context_features: expected (n, P) probabilities and (n, 3) points, got {p.shape} and "
                         f"{pts.shape}")
    from scipy import ndimage

    cfg = config
    pad = max(max(cfg.sizes) // 2, max((abs(o) for o in cfg.offsets), default=0) + cfg.sizes[0] // 2) + 1
    ijk = np.floor((pts - pts.min(axis=0)) / cfg.cell).astype(np.int64) + pad
    shape = tuple(int(s) for s in ijk.max(axis=0) + pad + 1)
    n, P = p.shape
    grid = np.zeros((int(np.prod(shape)), P + 1), dtype=np.float32)
    np.add.at(grid, np.ravel_multi_index(ijk.T, shape), np.hstack([p, np.ones((n, 1), dtype=np.float32)]))
    grid = grid.reshape(*shape, P + 1)
    cols = [p]
    for k, size in enumerate(cfg.sizes):
        box = ndimage.uniform_filter(grid, size=(size, size, size, 1), mode="constant")
        for dk in (0, *cfg.offsets) if k == 0 else (0,):
            b = box[ijk[:, 0], ijk[:, 1], ijk[:, 2] + dk]
            count = b[:, P:]
            cols += [b[:, :P] / np.maximum(count, 1e-12), count * (size ** 3 / n)]
    if extra is not None:
        e = np.asarray(extra, dtype=np.float32)
        if e.ndim != 2 or len(e) != n:
            raise ValueError(f"context_features: extra must be (n, E) with n = {n}, got {e.shape}")
        cols.append(e)
    return np.hstack(cols).astype(np.float32)
