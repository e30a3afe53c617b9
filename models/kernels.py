"""Compiled (numba) inner loops of the hull front end: the shape context's binning and the octree carve's
footprint tests.

Imported lazily by ``models.descriptors`` and ``models.carve`` (numba is the one dependency beyond the
runtime's numpy / scipy stack); each has a numpy reference path beside it that the tests compare with.

Why own loops and not a library: the shape context must reproduce the float32 numpy pipeline of
``descriptors._shape_context_reference`` bit for bit (datasets store it). So the transcendental functions
(arctan2, sqrt, log) stay numpy's own float32 ufuncs, and only the exactly rounded elementwise steps
(differences, products, sums, floor, clip) and the histogram are fused here: IEEE float32 + and * round
the same in numba (no fused multiply-add without fastmath) as in numpy, so the bins are identical.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def pair_offsets(X, Y, Z, a, b, dx, dy, dz, h2, r2):
    """Rows a..b of the pair tables: d = p_j - p_i (float32), h2 = dx^2 + dy^2, r2 = h2 + dz^2, rounded
    step by step in float32 exactly as the reference's ``h2 = dx*dx; h2 += dy*dy; dz *= dz; h2 += dz``."""
    n = X.shape[0]
    for i in range(a, b):
        xi, yi, zi = X[i], Y[i], Z[i]
        for j in range(n):
            ex = X[j] - xi
            ey = Y[j] - yi
            ez = Z[j] - zi
            hh = ex * ex + ey * ey
            dx[i - a, j] = ex
            dy[i - a, j] = ey
            dz[i - a, j] = ez
            h2[i - a, j] = hh
            r2[i - a, j] = hh + ez * ez


@njit(cache=True)
def angle_bins(el, az, half_pi, e_scale, pi, a_scale, n_el, n_az, out):
    """out = e * A + a from float32 elevation / azimuth angles, as the reference: floor((angle + offset)
    * scale) capped at n - 1 (no lower clip: the reference has none)."""
    rows, n = el.shape
    for i in range(rows):
        for j in range(n):
            e = math.floor((el[i, j] + half_pi) * e_scale)
            t = math.floor((az[i, j] + pi) * a_scale)
            out[i, j] = min(e, n_el - 1) * n_az + min(t, n_az - 1)


@njit(cache=True)
def radial_histogram(logr, ea, log_c, inv, n_r, EA, D):
    """(n, D) int32 counts of the pairs i != j: bin i*D + r*EA + ea[i, j], r = clip(floor((log r - log_c)
    * inv), 0, n_r - 1) in float32; an index outside [0, n*D) (the reference's uncapped azimuth -1 on
    row 0) is dropped as the reference's dump row drops it."""
    n = logr.shape[0]
    counts = np.zeros(n * D, dtype=np.int32)
    top = np.float32(n_r - 1)
    zero = np.float32(0)
    k = np.empty(n, dtype=np.int64)
    for i in range(n):
        base = i * D
        for j in range(n):  # branch-free, so it vectorises
            v = np.floor((logr[i, j] - log_c) * inv)
            v = max(zero, min(top, v))  # -inf (a duplicate sample, r = 0) -> 0
            k[j] = base + np.int64(v) * EA + ea[i, j]
        k[i] = -1  # the self-pair
        for j in range(n):
            if 0 <= k[j] < n * D:
                counts[k[j]] += 1
    return counts.reshape(n, D)
