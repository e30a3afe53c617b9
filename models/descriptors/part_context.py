"""Context features of the part forest's second stage: each sampled voxel's first-stage part probabilities
and their means over the boxes around it and above and below it (auto-context, Tu & Bai 2010).

Why: the first stage labels each voxel alone, and a wrist is a few voxels between a forearm and a hand.
The second stage sees the first stage's labels around each voxel (a wrist voxel has forearm on one side,
hand on the other), which the shape context, binned over the whole body, does not resolve.

Why a grid: the probabilities of the frame's sampled voxels (``DescriptorConfig.n_samples`` of them, in
metres) are summed, with the sample count alongside, into cells of a third of a box's edge, summed over 3 x 3
x 3 cells, and read back (trilinear between cell centres) at each voxel and at points above and below it:
the mean
probability of each part in the box, and the box's share of the samples. Pair lists of the samples within
15-20 cm (``scipy.spatial.cKDTree``) give the same means but cost ~10x more (~300k pairs a frame), and
``scipy.ndimage.uniform_filter`` of one fine grid ~4x more. The
features depend on neither the yaw (boxes are axis-aligned, offsets are vertical) nor the order of the
samples beyond float summation, which is fixed by the sample order.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, fields

import numpy as np

__all__ = ["ContextConfig", "context_features"]


@dataclass(frozen=True)
class ContextConfig:
    """Settings of the context features; they travel in a trained classifier (``context_config_``).

    boxes: box edges, metres (0.09-1.5), whose means are read at each voxel; offsets: vertical offsets, metres, at
    which the first box is also read (above: > 0). Each box is summed on a grid of a third of its edge.
    """

    boxes: tuple[float, ...] = (0.135, 0.315)
    offsets: tuple[float, ...] = (-0.18, -0.09, 0.09, 0.18)

    def __post_init__(self):
        object.__setattr__(self, "boxes", tuple(self.boxes))
        object.__setattr__(self, "offsets", tuple(self.offsets))
        # the lower bound keeps the grid's memory bounded whatever a model file says (a 3 cm cell: a hull
        # filling a 4 x 4 x 2.5 m carve volume is ~1.5M cells of 32 float32)
        if not self.boxes or any(isinstance(b, bool) or not isinstance(b, int | float) or not 0.09 <= b <= 1.5
                                 for b in self.boxes):
            raise ValueError(f"ContextConfig: field 'boxes' must be edges in [0.09, 1.5] m, got {self.boxes!r}")
        if any(isinstance(o, bool) or not isinstance(o, int | float) or abs(o) > 1.0 for o in self.offsets):
            raise ValueError(f"ContextConfig: field 'offsets' must be metres in [-1, 1], got {self.offsets!r}")

    def dim(self, n_parts: int, n_extra: int) -> int:
        """Columns of ``context_features`` for ``n_parts`` probabilities and ``n_extra`` appended columns."""
        return n_parts + (n_parts + 1) * (len(self.boxes) + len(self.offsets)) + n_extra

    def to_dict(self) -> dict:
        return {k: list(v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> ContextConfig:
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"ContextConfig: unknown field(s) {sorted(unknown)}")
        return cls(**d)


@functools.cache
def _kernels():
    from models._jit import kernels

    return kernels("models.descriptors._kernels")


def _box_reads(values, pts, edge: float, dz: tuple[float, ...], reference: bool = False) -> list[np.ndarray]:
    """Sums of ``values`` (n, C) float32 over the box of ``edge`` metres around each point and around it
    shifted up by each of ``dz``: the values summed into cells of edge / 3, 3 x 3 x 3 cells added, read by
    trilinear interpolation between cell centres so each box is centred on its point. Compiled
    (``_kernels.box_sums``, ``trilinear_rows``); ``reference``: the same in numpy (equal to float32 rounding)."""
    cell = edge / 3.0
    reach = max((abs(d) for d in dz), default=0.0) / cell
    pad = np.array([3, 3, 3 + int(np.ceil(reach))])
    q = (pts - pts.min(axis=0)) / cell + pad
    ijk = np.floor(q).astype(np.int64)
    shape = tuple(int(s) for s in ijk.max(axis=0) + pad + 1)
    C = values.shape[1]
    if reference:
        grid = np.zeros((int(np.prod(shape)), C), dtype=np.float32)
        np.add.at(grid, np.ravel_multi_index(ijk.T, shape), values)
        box = grid.reshape(*shape, C)
        for axis in range(3):                              # 3-cell sums along each axis: a 27-cell box
            b = box.copy()
            lo, hi = [slice(None)] * 4, [slice(None)] * 4
            lo[axis], hi[axis] = slice(0, -1), slice(1, None)
            b[tuple(hi)] += box[tuple(lo)]
            b[tuple(lo)] += box[tuple(hi)]
            box = b
    else:
        box = _kernels().box_sums(ijk, np.ascontiguousarray(values, dtype=np.float32), *shape)
    out = []
    for d in dz:
        c = q - 0.5
        c[:, 2] += d / cell
        if not reference:
            out.append(_kernels().trilinear_rows(box, c))
            continue
        i0 = np.floor(c).astype(np.int64)
        f = (c - i0).astype(np.float32)
        acc = np.zeros((len(pts), C), dtype=np.float32)
        for corner in np.ndindex(2, 2, 2):
            w = np.prod(np.where(np.array(corner, dtype=bool), f, 1 - f), axis=1)
            i = i0 + np.array(corner)
            acc += w[:, None] * box[i[:, 0], i[:, 1], i[:, 2]]
        out.append(acc)
    return out


def context_features(proba, points, extra=None, config: ContextConfig = ContextConfig(),
                     reference: bool = False) -> np.ndarray:
    """(n, config.dim(P, E)) float32: [proba | per box: mean proba, sample share | extra] of the sampled voxels.

    proba: (n, P) first-stage probabilities; points: (n, 3) their centres, metres, Z up; extra: (n, E)
    columns appended as they are (the voxels' geodesic features), or None. The boxes: ``config.boxes[0]``
    at the voxel and at ``config.offsets`` above it, then the other boxes at the voxel. ``reference``: the
    numpy path of the box sums.
    """
    p = np.asarray(proba, dtype=np.float32)
    pts = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or pts.shape != (len(p), 3) or len(p) == 0:
        raise ValueError(f"context_features: expected (n, P) probabilities and (n, 3) points, got {p.shape} and "
                         f"{pts.shape}")
    n, P = p.shape
    values = np.hstack([p, np.ones((n, 1), dtype=np.float32)])
    cols = [p]
    for k, edge in enumerate(config.boxes):
        reads = _box_reads(values, pts, float(edge), (0.0, *config.offsets) if k == 0 else (0.0,), reference)
        for b in reads:
            count = b[:, P:]
            cols += [b[:, :P] / np.maximum(count, 1e-6), count * (27.0 / n)]
    if extra is not None:
        e = np.asarray(extra, dtype=np.float32)
        if e.ndim != 2 or len(e) != n:
            raise ValueError(f"context_features: extra must be (n, E) with n = {n}, got {e.shape}")
        cols.append(e)
    return np.hstack(cols).astype(np.float32)
