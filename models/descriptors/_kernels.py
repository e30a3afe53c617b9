"""Compiled binning of the 3D shape context (``models.descriptors.shape_context``).

Why own loops and not a library: the shape context must reproduce the float32 numpy pipeline of
``shape_context._shape_context_reference`` bit for bit (datasets store it), yet the float32 arctan2 / log per
pair are most of its cost. So the exactly rounded elementwise steps (differences, products, sums, sqrt)
are the reference's own (IEEE float32 + * sqrt round the same in numba, no fused multiply-add without
fastmath), the log is replaced by exact distance thresholds, and the arctan2 by a polynomial whose bin
is trusted only away from bin edges; the few pairs near an edge are binned by numpy's own operations.
"""

from __future__ import annotations

import math

import numpy as np

from models._jit import njit

#: Odd minimax-like polynomial for atan on [0, 1] (degree 13): |error| < 3.3e-7 rad evaluated in float32,
#: far inside ``SC_TOL`` (the tests measure it).
ATAN_COEFFS = (0.99999611, -0.33317368, 0.19807816, -0.13233342, 0.07962367, -0.03360422, 0.00681179)
#: Half-width, in bin units, of the band around a bin edge where the polynomial's angle does not decide
#: the bin: such pairs go back to numpy's float32 arctan2 (``descriptors._edge_pairs``). 1e-4 of a bin is
#: ~3e-5 rad, 100x the polynomial's error plus the reference's own float32 rounding (~1e-6 rad).
SC_TOL = 1e-4


@njit(cache=True, inline="always")
def _atan_ratio(y, x):
    """atan2 for |y|, |x| (float32, not both 0) in [0, pi/2], by the polynomial on min / max."""
    mn, mx = min(y, x), max(y, x)
    a = mn / max(mx, np.float32(1e-30))  # both 0: 0 (the callers replace that case)
    s = a * a
    c0, c1, c2, c3, c4, c5, c6 = ATAN_COEFFS
    p = np.float32(c6)
    p = p * s + np.float32(c5)
    p = p * s + np.float32(c4)
    p = p * s + np.float32(c3)
    p = p * s + np.float32(c2)
    p = p * s + np.float32(c1)
    p = p * s + np.float32(c0)
    p = p * a
    return np.float32(math.pi / 2) - p if y > x else p


@njit(cache=True, fastmath={"reassoc"})
def _sum64(v, m):
    """float64 sum of v[:m] in any order (vectorised; ``reassoc`` here only, never on the pair maths)."""
    s = 0.0
    for j in range(m):
        s += np.float64(v[j])
    return s


@njit(cache=True)
def pair_distance_sum(X, Y, Z):
    """Sum over ordered pairs i != j of the reference's float32 distance sqrt((dx^2 + dy^2) + dz^2),
    in float64: each unordered pair once, doubled (d_ji = -d_ij exactly, so both distances are equal)."""
    n = X.shape[0]
    r = np.empty(n, dtype=np.float32)
    total = 0.0
    for i in range(n - 1):
        xi, yi, zi = X[i], Y[i], Z[i]
        m = n - i - 1
        for j in range(m):
            ex = X[i + 1 + j] - xi
            ey = Y[i + 1 + j] - yi
            ez = Z[i + 1 + j] - zi
            r[j] = np.sqrt((ex * ex + ey * ey) + ez * ez)
        total += _sum64(r, m)
    return 2.0 * total


@njit(cache=True)
def near_minus_pi_rows(X, Y, rows):
    """(len(rows),) bool: does row i have a pair with an azimuth within ~1e-4 rad of -pi (dx < 0,
    dy <= 0, |dy| < 1e-4 |dx|) or a non-finite offset? The candidates for the reference's azimuth bin -1
    (``descriptors._spill_rows`` decides them): float32 arctan2 can step below -pi only within a few
    ulp (~1e-6 rad) of it. float32 offsets as the reference computes them."""
    out = np.zeros(rows.shape[0], dtype=np.bool_)
    zero, eps = np.float32(0), np.float32(1e-4)
    for p in range(rows.shape[0]):
        i = rows[p]
        xi, yi = X[i], Y[i]
        hit = False
        for j in range(X.shape[0]):
            dx = X[j] - xi
            dy = Y[j] - yi
            hit |= ((dx < zero) & (dy <= zero) & (dy > eps * dx)) | ~np.isfinite(dx) | ~np.isfinite(dy)
        out[p] = hit
    return out


@njit(cache=True, inline="always")
def _sc_consts(r_thr, n_el, n_az, e_zero, a_zero, tol):
    """The per-pair binning's constants, as ``shape_context_counts`` and ``shape_context_counts_all``
    use them (one place, so both kernels run the same operations)."""
    t = np.empty(16, dtype=np.float32)
    t[:] = np.inf
    t[: r_thr.shape[0]] = r_thr
    thr = (t[0], t[1], t[2], t[3], t[4], t[5], t[6], t[7], t[8], t[9], t[10], t[11], t[12], t[13], t[14], t[15])
    s = (np.int32(a_zero[0]), np.int32(a_zero[1]), np.int32(a_zero[2]), np.int32(a_zero[3]),
         np.int32(a_zero[4]), np.int32(a_zero[5]), np.int32(a_zero[6]), np.int32(a_zero[7]),
         np.int32(a_zero[8]), np.int32(a_zero[9]), np.int32(a_zero[10]), np.int32(a_zero[11]))
    f = (np.float32(n_el / math.pi), np.float32(n_az / (2.0 * math.pi)), np.float32(math.pi / 2),
         np.float32(math.pi), np.float32(0.5), np.float32(n_el - 0.5), np.float32(tol))
    i = (np.int32(n_el - 1), np.int32(n_az - 1), np.int32(n_az), np.int32(n_el * n_az), np.int32(e_zero))
    return thr, s, f, i, e_zero < 0


@njit(cache=True, inline="always")
def _sc_shared(ex, ey, ez, thr):
    """What a pair and its reverse share (their offsets differ only in sign, IEEE subtraction being
    antisymmetric, so every magnitude below is bitwise the same): the radial bin from the distance
    r = sqrt((dx^2 + dy^2) + dz^2), and the polynomial angles of the elevation (atan2(|dz|, h)) and
    the azimuth (atan2(|dy|, |dx|)) on [0, pi/2]."""
    t0, t1, t2, t3, t4, t5, t6, t7, t8, t9, t10, t11, t12, t13, t14, t15 = thr
    hh = ex * ex + ey * ey
    h = np.sqrt(hh)
    r = np.sqrt(hh + ez * ez)
    rb = (np.int32(r >= t0) + np.int32(r >= t1) + np.int32(r >= t2) + np.int32(r >= t3)
          + np.int32(r >= t4) + np.int32(r >= t5) + np.int32(r >= t6) + np.int32(r >= t7)
          + np.int32(r >= t8) + np.int32(r >= t9) + np.int32(r >= t10) + np.int32(r >= t11)
          + np.int32(r >= t12) + np.int32(r >= t13) + np.int32(r >= t14) + np.int32(r >= t15))
    return rb, _atan_ratio(abs(ez), h), _atan_ratio(abs(ey), abs(ex))


@njit(cache=True, inline="always")
def _sc_code(ex, ey, ez, rb, th0, ta0, s, f, ii, e_zero_amb):
    """The pair's flat bin rb * EA + e * A + a (>= 0), or -1 - (4 * known + code) when an angle is
    within ``tol`` bins of an edge (see ``shape_context_counts``). Branch-free (selects) so loops over
    pairs vectorise."""
    s0, s1, s2, s3, s4, s5, s6, s7, s8, s9, s10, s11 = s
    e_sc, a_sc, hp, pi, half, e_top, ftol = f
    e_last, a_last, n_az32, EA, e_zero = ii
    zero = np.float32(0)
    # elevation: atan2(dz, h), h >= 0
    th = -th0 if ez < zero else th0
    ve = (th + hp) * e_sc
    ie = min(max(np.int32(np.floor(ve)), np.int32(0)), e_last)
    e_amb = (abs(ve - np.floor(ve + half)) < ftol) & (ve > half) & (ve < e_top)
    ez0 = ez == zero
    ie = e_zero if ez0 else ie
    e_amb = e_zero_amb if ez0 else e_amb
    # azimuth: atan2(dy, dx)
    ta = pi - ta0 if ex < zero else ta0
    ta = -ta if ey < zero else ta
    va = (ta + pi) * a_sc
    ia = min(max(np.int32(np.floor(va)), np.int32(0)), a_last)
    a_amb = abs(va - np.floor(va + half)) < ftol
    zx, zy = ex == zero, ey == zero
    sy, sx = math.copysign(1.0, ey) < 0, math.copysign(1.0, ex) < 0
    a_b = (s3 if sx else s2) if sy else (s1 if sx else s0)       # both zero
    a_x = (s7 if sx else s6) if sy else (s5 if sx else s4)       # dx == 0 only
    a_y = (s11 if sx else s10) if sy else (s9 if sx else s8)     # dy == 0 only
    a0 = (a_b if zy else a_x) if zx else a_y
    ia = a0 if (zx | zy) else ia
    a_amb = (a0 < 0) if (zx | zy) else a_amb
    kk = rb * EA + (np.int32(0) if e_amb else ie * n_az32) + (np.int32(0) if a_amb else ia)
    code = np.int32(e_amb) + 2 * np.int32(a_amb)
    return -1 - (kk * 4 + code) if (e_amb | a_amb) else kk


@njit(cache=True)
def shape_context_counts(X, Y, Z, rows, r_thr, n_el, n_az, e_zero, a_zero, tol, amb):
    """(len(rows), D) uint16 shape-context counts of rows ``rows`` (int64 sample indices) of the
    reference's bins, and the pairs it could not decide.

    Per pair (float32, as the reference): d = p_j - p_i, h = sqrt(dx^2 + dy^2), r = sqrt(h^2 + dz^2).
    Radial bin = number of thresholds ``r_thr`` (16, padded with +inf) at or below r: the thresholds are
    where the reference's float32 log binning steps (``descriptors._radial_thresholds``), so this is exact.
    Angles: the polynomial atan2 (``_atan_ratio``) to ~3e-7 rad; its bin is the reference's unless the
    angle lies within ``tol`` bins of an edge (interior edges for elevation, every edge for azimuth,
    whose first and last meet at +-pi): those pairs are written to ``amb`` (3, cap) as (p, j, 4 * known
    + code), p the pair's row's position in ``rows``, and left out of the counts; ``known`` is the bin
    index without the undecided angle's term, code bit 0 / 1: elevation / azimuth undecided. Exact cases
    (C99 Annex F values of atan2, whatever the magnitudes): dz == 0 gives elevation bin ``e_zero``
    (atan2(+-0, h >= 0) = +-0); dx == 0 or dy == 0 gives azimuth bin
    ``a_zero[8 (dx != 0) + 4 (dy != 0) + 2 signbit(dy) + signbit(dx)]``
    (``descriptors._zero_bins``); -1 in either means "no shortcut" (undecided). Returns (counts, number
    of undecided pairs), or (counts, -1) when ``amb`` overflowed. All rows at once:
    ``shape_context_counts_all`` (the same counts, each unordered pair's shared work done once).
    """
    n = X.shape[0]
    D = (r_thr.shape[0] + 1) * n_el * n_az
    counts = np.zeros((rows.shape[0], D), dtype=np.uint16)
    k = np.empty(n, dtype=np.int32)
    thr, s, f, ii, e_zero_amb = _sc_consts(r_thr, n_el, n_az, e_zero, a_zero, tol)
    cap = amb.shape[1]
    m = 0
    for p in range(rows.shape[0]):
        i = rows[p]
        xi, yi, zi = X[i], Y[i], Z[i]
        for j in range(n):  # branch-free (selects), so it vectorises
            ex = X[j] - xi
            ey = Y[j] - yi
            ez = Z[j] - zi
            rb, th0, ta0 = _sc_shared(ex, ey, ez, thr)
            k[j] = _sc_code(ex, ey, ez, rb, th0, ta0, s, f, ii, e_zero_amb)
        k[i] = -1  # the self-pair (code 0: never an undecided pair)
        for j in range(n):
            kk = k[j]
            if kk >= 0:
                counts[p, kk] += 1
            elif kk != -1:
                if m == cap:
                    return counts, -1  # most pairs on an edge: the reference is as fast
                amb[0, m] = p
                amb[1, m] = j
                amb[2, m] = -1 - kk
                m += 1
    return counts, m


#: Rows per tile of ``shape_context_counts_all``: two tiles' count rows (2 x 64 x 3.2 kB) stay in L2.
SC_TILE = 64


@njit(cache=True)
def shape_context_counts_all(X, Y, Z, r_thr, n_el, n_az, e_zero, a_zero, tol, amb):
    """``shape_context_counts`` of every row (rows = 0 .. n - 1): the same counts and undecided pairs
    (in another order), with each unordered pair's distance, radial bin and polynomial angles computed
    once for both of its ordered pairs (``_sc_shared``: the reverse offset is the exact negation), then
    each direction binned by its own signed offsets (``_sc_code``, the zero cases included). Pairs run
    in tiles of ``SC_TILE`` x ``SC_TILE`` rows so both tiles' count rows stay in cache."""
    n = X.shape[0]
    D = (r_thr.shape[0] + 1) * n_el * n_az
    counts = np.zeros((n, D), dtype=np.uint16)
    T = SC_TILE
    kf = np.empty((T, T), dtype=np.int32)   # kf[a, b]: pair (i, j) = (a0 + a, b0 + b), row i
    kr = np.empty((T, T), dtype=np.int32)   # kr[a, b]: its reverse (j, i), row j
    thr, s, f, ii, e_zero_amb = _sc_consts(r_thr, n_el, n_az, e_zero, a_zero, tol)
    m = 0
    for a0 in range(0, n, T):
        a1 = min(n, a0 + T)
        for b0 in range(a0, n, T):
            b1 = min(n, b0 + T)
            for i in range(a0, a1):
                xi, yi, zi = X[i], Y[i], Z[i]
                ra, rr = kf[i - a0], kr[i - a0]
                # unsigned offsets: no negative-index wraparound, so the loop vectorises (selects only)
                xb, yb, zb = X[b0:b1], Y[b0:b1], Z[b0:b1]
                for u in range(np.uint64(max(b0, i + 1) - b0), np.uint64(b1 - b0)):
                    ex = xb[u] - xi
                    ey = yb[u] - yi
                    ez = zb[u] - zi
                    rb, th0, ta0 = _sc_shared(ex, ey, ez, thr)
                    ra[u] = _sc_code(ex, ey, ez, rb, th0, ta0, s, f, ii, e_zero_amb)
                    rr[u] = _sc_code(xi - xb[u], yi - yb[u], zi - zb[u], rb, th0, ta0, s, f, ii, e_zero_amb)
            for i in range(a0, a1):
                for j in range(max(b0, i + 1), b1):
                    m = _sc_tally(counts, amb, m, i, j, kf[i - a0, j - b0])
                    if m < 0:
                        return counts, -1
            for j in range(b0, b1):
                for i in range(a0, min(a1, j)):
                    m = _sc_tally(counts, amb, m, j, i, kr[i - a0, j - b0])
                    if m < 0:
                        return counts, -1
    return counts, m


@njit(cache=True, inline="always")
def _sc_tally(counts, amb, m, row, other, kk):
    """Count the pair (row, other) in bin kk, or, for an undecided one (kk < 0), record it as amb's m-th
    entry; the next free entry, or -1 when amb is full."""
    if kk >= 0:
        counts[row, kk] += 1
        return m
    if m == amb.shape[1]:
        return -1
    amb[0, m] = row
    amb[1, m] = other
    amb[2, m] = -1 - kk
    return m + 1


@njit(cache=True)
def counts_to_rows(counts, extra, den):
    """float32 rows (counts + one per flat index in ``extra``) / den, as the reference divides."""
    flat = counts.ravel()
    for q in range(extra.shape[0]):
        flat[extra[q]] += 1
    out = np.empty(counts.shape, dtype=np.float32)
    d = np.float32(den)
    for i in range(counts.shape[0]):
        for b in range(counts.shape[1]):
            out[i, b] = np.float32(counts[i, b]) / d
    return out


@njit(cache=True)
def box_sums(ijk, values, nx, ny, nz):
    """(nx, ny, nz, C) float32: ``values`` (n, C) float32 summed into grid cells ``ijk`` (n, 3), then over
    each 3 x 3 x 3 block of cells around a cell (zero beyond the grid): the context stage's box sums
    (``models.descriptors.part_context``), in the reference's order (cells in sample order, then the
    three axes in turn, each cell's left, own and right neighbours)."""
    C = values.shape[1]
    g = np.zeros((nx, ny, nz, C), dtype=np.float32)
    for n in range(ijk.shape[0]):
        i, j, k = ijk[n, 0], ijk[n, 1], ijk[n, 2]
        for c in range(C):
            g[i, j, k, c] += values[n, c]
    h = np.empty_like(g)
    for axis in range(3):
        for i in range(nx):
            for j in range(ny):
                for k in range(nz):
                    for c in range(C):
                        s = g[i, j, k, c]
                        if axis == 0:
                            if i > 0:
                                s += g[i - 1, j, k, c]
                            if i < nx - 1:
                                s += g[i + 1, j, k, c]
                        elif axis == 1:
                            if j > 0:
                                s += g[i, j - 1, k, c]
                            if j < ny - 1:
                                s += g[i, j + 1, k, c]
                        else:
                            if k > 0:
                                s += g[i, j, k - 1, c]
                            if k < nz - 1:
                                s += g[i, j, k + 1, c]
                        h[i, j, k, c] = s
        g, h = h, g
    return g


@njit(cache=True)
def trilinear_rows(grid, q):
    """(n, C) float32: ``grid`` (X, Y, Z, C) read by trilinear interpolation at ``q`` (n, 3) float64 grid
    coordinates (cell centres at integers; every corner must lie in the grid)."""
    C = grid.shape[3]
    out = np.zeros((q.shape[0], C), dtype=np.float32)
    for n in range(q.shape[0]):
        i0, j0, k0 = int(math.floor(q[n, 0])), int(math.floor(q[n, 1])), int(math.floor(q[n, 2]))
        fx = np.float32(q[n, 0] - i0)
        fy = np.float32(q[n, 1] - j0)
        fz = np.float32(q[n, 2] - k0)
        for a in range(2):
            wa = fx if a else np.float32(1.0) - fx
            for b in range(2):
                wb = fy if b else np.float32(1.0) - fy
                for d in range(2):
                    wd = fz if d else np.float32(1.0) - fz
                    w = wa * wb * wd
                    for c in range(C):
                        out[n, c] += w * grid[i0 + a, j0 + b, k0 + d, c]
    return out
