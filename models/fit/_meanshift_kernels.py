"""Compiled mean-shift (``models.fit.meanshift``): the same Gaussian-kernel iteration per part as the
numpy reference, with a vectorisable exp of non-positive arguments.
"""

from __future__ import annotations

import math

import numpy as np

from models._jit import njit

#: exp by Cody-Waite reduction to |r| <= ln 2 / 2 and a degree-13 Taylor polynomial (relative error
#: < 1e-15): libm's exp is a call per value, this vectorises.
_LOG2E, _LN2_HI, _LN2_LO = 1.4426950408889634, 0.6931471803691238, 1.9082149292705877e-10
_EXP_COEFFS = tuple(1.0 / math.factorial(k) for k in range(14))


@njit(cache=True)
def exp_nonpositive(a, out, bits):
    """out[:m] = exp(a[:m]) for a <= 0 (m = len(a)); values below -708 give 0 (libm: < 3e-308)."""
    m = a.shape[0]
    c = _EXP_COEFFS
    for j in range(m):
        x = max(a[j], -708.0)
        k = np.floor(x * _LOG2E + 0.5)
        r = (x - k * _LN2_HI) - k * _LN2_LO
        p = c[13]
        p = p * r + c[12]
        p = p * r + c[11]
        p = p * r + c[10]
        p = p * r + c[9]
        p = p * r + c[8]
        p = p * r + c[7]
        p = p * r + c[6]
        p = p * r + c[5]
        p = p * r + c[4]
        p = p * r + c[3]
        p = p * r + c[2]
        p = p * r + c[1]
        p = p * r + c[0]
        out[j] = p if a[j] >= -708.0 else 0.0
        bits[j] = (np.int64(k) + 1023) << 52  # 2**k
    scale = bits[:m].view(np.float64)
    for j in range(m):
        out[j] *= scale[j]


@njit(cache=True, fastmath={"reassoc"})
def _moments(px, py, pz, g, m):
    """(sum g, sum g x, sum g y, sum g z) over the first m entries, in any order (vectorised)."""
    s = sx = sy = sz = 0.0
    for j in range(m):
        s += g[j]
        sx += g[j] * px[j]
        sy += g[j] * py[j]
        sz += g[j] * pz[j]
    return s, sx, sy, sz


@njit(cache=True)
def mean_shift_modes(x, w, h, floor, start, n_iter, tol):
    """Weighted Laplacian-kernel mean-shift of ``models.fit.meanshift.mean_shift``, one part at a time.

    x (N, 3); w (P, N) weights; h, floor (P,); start (P, 3). Each part iterates until its step is below
    ``tol`` or ``n_iter`` steps, as the numpy version; voxels of weight exactly 0 (most of a forest's
    probabilities) are skipped, which changes nothing. A part's voxels are packed contiguous and the
    kernel's exp is ``exp_nonpositive``, so the loops vectorise; sums run in another order than numpy's.
    Returns (centres (P, 3), confidence (P,)).
    """
    P, N = w.shape
    out = start.copy()
    conf = np.zeros(P)
    px, py, pz, pw = np.empty(N), np.empty(N), np.empty(N), np.empty(N)
    d, a, e, g = np.empty(N), np.empty(N), np.empty(N), np.empty(N)
    bits = np.empty(N, dtype=np.int64)
    for p in range(P):
        cx, cy, cz = out[p, 0], out[p, 1], out[p, 2]
        inv_h = 1.0 / h[p]
        fl = floor[p]
        m = 0
        for j in range(N):
            if w[p, j] != 0.0:
                px[m], py[m], pz[m], pw[m] = x[j, 0], x[j, 1], x[j, 2], w[p, j]
                m += 1
        for _ in range(n_iter):
            for j in range(m):
                dx, dy, dz = px[j] - cx, py[j] - cy, pz[j] - cz
                d[j] = math.sqrt(dx * dx + dy * dy + dz * dz)
                a[j] = -d[j] * inv_h
            exp_nonpositive(a[:m], e, bits)
            for j in range(m):
                g[j] = pw[j] * e[j] / max(d[j], fl)
            s, sx, sy, sz = _moments(px, py, pz, g, m)
            if not s > 1e-300:
                break
            nx, ny, nz_ = sx / s, sy / s, sz / s
            step = math.sqrt((nx - cx) ** 2 + (ny - cy) ** 2 + (nz_ - cz) ** 2)
            cx, cy, cz = nx, ny, nz_
            if step < tol:
                break
        out[p, 0], out[p, 1], out[p, 2] = cx, cy, cz
        for j in range(m):
            dx, dy, dz = px[j] - cx, py[j] - cy, pz[j] - cz
            a[j] = -math.sqrt(dx * dx + dy * dy + dz * dz) * inv_h
        exp_nonpositive(a[:m], e, bits)
        f = 0.0
        for j in range(m):
            f += pw[j] * e[j]
        conf[p] = f / N
    return out, conf
