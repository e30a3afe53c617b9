"""Weighted mean-shift per body part (the paper's eq. 2): part centres from per-voxel part probabilities.

Density of part i at x: f_i(x) = sum_j w_ij exp(-||x - x_j|| / h_i), w_ij = P(part i | voxel j).
Why weighted mean-shift and not the probability-weighted mean: voxels classified with low confidence
(and far-away confusions of the left/right or upper/lower twin of a part) pull the mean off the
part; the mode of the kernel density stays on the densest, most confident cluster (the paper's Fig. 3).

The iteration is the exact fixed point of grad f_i = 0 for this (Laplacian) kernel:
x <- sum_j g_ij x_j / sum_j g_ij with g_ij = w_ij exp(-d_ij / h_i) / max(d_ij, eps) — the
1/d factor is the kernel's derivative; ``eps`` (half a voxel by default) keeps it finite at voxel
centres. All 31 parts iterate together as one (31, N) array operation.
"""

from __future__ import annotations

import numpy as np

from models.body.parts import N_PARTS

#: Shotton et al. 2011's mean-shift bandwidth (metres); the default for every part until fitted.
DEFAULT_BANDWIDTH = 0.065

#: Per-part bandwidths (metres) and probability thresholds the fits choose from (Shotton et al. 2011
#: threshold at 0.14).
BANDWIDTH_GRID = (0.02, 0.03, 0.045, 0.065, 0.09, 0.13, 0.2)
MIN_PROB_GRID = (0.0, 0.05, 0.1, 0.15, 0.2, 0.3)

__all__ = ["BANDWIDTH_GRID", "DEFAULT_BANDWIDTH", "MIN_PROB_GRID", "fit_bandwidths", "fit_min_prob", "mean_shift",
           "start_points"]


def _bandwidths(bandwidth, n_parts: int) -> np.ndarray:
    h = np.broadcast_to(np.asarray(bandwidth, dtype=np.float64), (n_parts,)).copy()
    if not np.all(np.isfinite(h)) or np.any(h <= 0):
        raise ValueError(f"mean_shift: bandwidths must be positive metres, got {h}")
    return h


def start_points(points: np.ndarray, probs: np.ndarray, top_k: int = 5) -> np.ndarray:
    """(P, 3) probability-weighted mean per part; a part without weight starts at its top-K voxels' mean.

    A part with (almost) no probability mass anywhere is still located (the design's rule: from its
    ``top_k`` most probable voxels), so every part always has a centre.
    """
    w = probs.T                                        # (P, N)
    mass = w.sum(axis=1)
    out = (w @ points) / np.maximum(mass, 1e-12)[:, None]
    weak = mass < 1e-6
    if np.any(weak):
        k = min(top_k, len(points))
        top = np.argpartition(-w[weak], k - 1, axis=1)[:, :k]
        out[weak] = points[top].mean(axis=1)
    return out


def mean_shift(points, probs, bandwidth=DEFAULT_BANDWIDTH, start=None, n_iter: int = 30, tol: float = 1e-4,
               eps: float | None = None, min_prob: float | np.ndarray = 0.0, top_k: int = 5, reference: bool = False):
    """Mode of each part's weighted kernel density.

    points: (N, 3) voxel centres, metres. probs: (N, P) part probabilities (P = 31). bandwidth: scalar or
    (P,) metres. start: (P, 3) start points (default: :func:`start_points`). min_prob: probabilities
    below it count as 0 (Shotton's threshold; 0 keeps them all). eps: distance floor of the 1/d factor
    (default h/4).
    Returns (centres (P, 3) metres, confidence (P,)): confidence is the density at the mode divided by
    the number of voxels — about "how much confident mass sits within a bandwidth", comparable across
    frames, used to weight the skeleton fit.

    It runs compiled (``_meanshift_kernels.mean_shift_modes``: the same iteration per part over the non-zero
    weights only, with a vectorised exp and the sums in another order, so centres agree to ~1e-12 m);
    ``reference=True`` runs the numpy version.
    """
    x = np.asarray(points, dtype=np.float64)
    p = np.asarray(probs, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or len(x) == 0:
        raise ValueError(f"mean_shift: points must have shape (N, 3), N > 0, got {x.shape}")
    if p.ndim != 2 or p.shape[0] != len(x):
        raise ValueError(f"mean_shift: probs must have shape ({len(x)}, P), got {p.shape}")
    n_parts = p.shape[1]
    h = _bandwidths(bandwidth, n_parts)
    lo = np.broadcast_to(np.asarray(min_prob, dtype=np.float64), (n_parts,))
    w = np.where(p >= lo, p, 0.0).T if np.any(lo > 0) else p.T           # (P, N)
    c = start_points(x, p) if start is None else np.array(start, dtype=np.float64, copy=True)
    floor = (h / 4.0 if eps is None else np.full(n_parts, float(eps)))[:, None]
    if not reference:
        from models._jit import kernels

        _meanshift_kernels = kernels("models.fit._meanshift_kernels")
        return _meanshift_kernels.mean_shift_modes(np.ascontiguousarray(x), np.ascontiguousarray(w), h,
                                                   np.ascontiguousarray(floor[:, 0]), np.ascontiguousarray(c),
                                                   int(n_iter), float(tol))
    active = np.ones(n_parts, dtype=bool)
    xx = np.einsum("ij,ij->i", x, x)

    def dist(cc):
        """(A, N) distances by the |c|^2 + |x|^2 - 2 c.x expansion: one matmul, no (A, N, 3) temporary."""
        d2 = np.einsum("ij,ij->i", cc, cc)[:, None] + xx[None, :] - 2.0 * (cc @ x.T)
        return np.sqrt(np.maximum(d2, 0.0))

    for _ in range(n_iter):
        d = dist(c[active])                                               # (A, N)
        g = w[active] * np.exp(-d / h[active, None]) / np.maximum(d, floor[active])
        s = g.sum(axis=1)
        ok = s > 1e-300
        new = c[active].copy()
        new[ok] = (g[ok] @ x) / s[ok, None]
        step = np.linalg.norm(new - c[active], axis=1)
        c[active] = new
        idx = np.flatnonzero(active)
        active[idx[step < tol]] = False
        if not active.any():
            break
    d = dist(c)
    conf = (w * np.exp(-d / h[:, None])).sum(axis=1) / len(x)
    return c, conf


def fit_bandwidths(frames, grid=BANDWIDTH_GRID, min_prob=0.0, **kwargs) -> np.ndarray:
    """(P,) per-part bandwidth (metres) minimising the mean centre error over training frames.

    frames: iterable of (points (N, 3), probs (N, P), targets (P, 3)) — predicted probabilities on
    held-in frames and the true part targets (``models.body.parts.part_targets`` of the posed skeleton).
    Each part picks its own grid value: joint parts (small, often confused) and segment parts (long,
    confident) want different widths, which is why eq. 2 has h_i per part.
    """
    return fit_min_prob(frames, grid=(min_prob,), bandwidth_grid=grid, **kwargs)[1]


def _grid_errors(frames, grid, **kwargs) -> np.ndarray:
    """(G, P) summed centre error over frames for each bandwidth of the grid."""
    err = 0.0
    for points, probs, targets in frames:
        err = err + np.stack([np.linalg.norm(mean_shift(points, probs, h, **kwargs)[0] - targets, axis=1)
                              for h in grid])
    return err


def fit_min_prob(frames, grid=MIN_PROB_GRID, bandwidth_grid=BANDWIDTH_GRID,
                 **kwargs) -> tuple[np.ndarray, np.ndarray]:
    """((P,) probability thresholds, (P,) bandwidths) minimising each part's mean centre error over
    training frames (as :func:`fit_bandwidths`, jointly over both grids).

    Why a threshold: a part's probability is spread thinly over the whole hull (a hand is 1-2 % likely
    on every torso voxel), and that tail outweighs the part's own small cluster, so the mode is pulled
    to the body. Dropping probabilities below ~0.15 (Shotton's 0.14) leaves the cluster: on the default
    set's test split, centre error 85 -> 72 mm, hands 220 -> 156 mm, joints after the fit 79 -> 70 mm.
    """
    frames = list(frames)
    lo = np.asarray(grid, dtype=np.float64)
    hs = np.asarray(bandwidth_grid, dtype=np.float64)
    if not frames:
        return np.zeros(N_PARTS), np.full(N_PARTS, DEFAULT_BANDWIDTH)
    err = np.stack([_grid_errors(frames, hs, min_prob=m, **kwargs) for m in lo])   # (M, G, P)
    flat = err.reshape(-1, err.shape[-1]).argmin(axis=0)
    return lo[flat // len(hs)], hs[flat % len(hs)]
