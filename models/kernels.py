"""Compiled (numba) inner loops of the runtime: the shape context's binning, the octree carve's footprint
tests, the forest's walk, the skeleton fit's kinematics and mean-shift.

Imported lazily by ``models.descriptors``, ``models.carve`` and ``models.forest`` (numba is the one
dependency beyond the runtime's numpy / scipy stack); each has a numpy (or scikit-learn) reference path
beside it that the tests compare with.

Why own loops and not a library: the shape context must reproduce the float32 numpy pipeline of
``descriptors._shape_context_reference`` bit for bit (datasets store it), yet the float32 arctan2 / log per
pair are most of its cost. So the exactly rounded elementwise steps (differences, products, sums, sqrt)
are the reference's own (IEEE float32 + * sqrt round the same in numba, no fused multiply-add without
fastmath), the log is replaced by exact distance thresholds, and the arctan2 by a polynomial whose bin
is trusted only away from bin edges; the few pairs near an edge are binned by numpy's own operations.
"""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic


@njit(cache=True)
def integral_image(mask):
    """(H+1, W+1) int32 summed-area table of a bool mask (one pass; the same integers as two cumsums)."""
    H, W = mask.shape
    S = np.zeros((H + 1, W + 1), dtype=np.int32)
    for r in range(H):
        run = 0
        for c in range(W):
            run += mask[r, c]
            S[r + 1, c + 1] = S[r, c + 1] + run
    return S


@njit(cache=True, inline="always")
def _to_pixels(x, y, K, dist, has_dist):
    """``Camera.normalized_to_pixels`` for one point, the same operations in the same order."""
    if has_dist:
        k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        x, y = xd, yd
    return K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]


@njit(cache=True)
def cube_states(lo_w, ext, Rs, ts, Ks, dists, has_dist, sizes, tables):
    """Octree cube tests of ``carve._cube_states`` over every view: (undecided, full in all views) (M,).

    A cube leaves the views' loop as soon as one view finds its footprint empty (carved). Per view: the 8
    corners in camera space, footprint = pixel bounding box of their projections widened to every pixel
    touched, silhouette pixel count from the view's summed-area table (``tables[c]``, (H+1, W+1))."""
    M = lo_w.shape[0]
    C = Rs.shape[0]
    undecided = np.ones(M, dtype=np.bool_)
    full_all = np.ones(M, dtype=np.bool_)
    for m in range(M):
        for c in range(C):
            R = Rs[c]
            W, H = sizes[c, 0], sizes[c, 1]
            bx = lo_w[m, 0] * R[0, 0] + lo_w[m, 1] * R[0, 1] + lo_w[m, 2] * R[0, 2] + ts[c, 0]
            by = lo_w[m, 0] * R[1, 0] + lo_w[m, 1] * R[1, 1] + lo_w[m, 2] * R[1, 2] + ts[c, 1]
            bz = lo_w[m, 0] * R[2, 0] + lo_w[m, 1] * R[2, 1] + lo_w[m, 2] * R[2, 2] + ts[c, 2]
            umin, umax, vmin, vmax = np.inf, -np.inf, np.inf, -np.inf
            behind_any, behind_all = False, True
            for k in range(8):
                i, j, l = (k >> 2) & 1, (k >> 1) & 1, k & 1
                px = bx + i * (ext[m, 0] * R[0, 0]) + j * (ext[m, 1] * R[0, 1]) + l * (ext[m, 2] * R[0, 2])
                py = by + i * (ext[m, 0] * R[1, 0]) + j * (ext[m, 1] * R[1, 1]) + l * (ext[m, 2] * R[1, 2])
                pz = bz + i * (ext[m, 0] * R[2, 0]) + j * (ext[m, 1] * R[2, 1]) + l * (ext[m, 2] * R[2, 2])
                if pz <= 0:
                    behind_any = True
                    zz = 1.0
                else:
                    behind_all = False
                    zz = pz
                u, v = _to_pixels(px / zz, py / zz, Ks[c], dists[c], has_dist[c])
                u = 0.0 if np.isnan(u) else min(max(u, -1e7), 1e7)
                v = 0.0 if np.isnan(v) else min(max(v, -1e7), 1e7)
                umin, umax = min(umin, u), max(umax, u)
                vmin, vmax = min(vmin, v), max(vmax, v)
            c0 = np.int64(np.floor(umin + 0.5))
            c1 = np.int64(np.floor(umax + 0.5))
            r0 = np.int64(np.floor(vmin + 0.5))
            r1 = np.int64(np.floor(vmax + 0.5))
            area = (c1 - c0 + 1) * (r1 - r0 + 1)
            cc0, cc1 = min(max(c0, 0), W), min(max(c1 + 1, 0), W)
            rr0, rr1 = min(max(r0, 0), H), min(max(r1 + 1, 0), H)
            S = tables[c]
            count = np.int64(S[rr1, cc1]) - S[rr0, cc1] - S[rr1, cc0] + S[rr0, cc0]
            empty = (count == 0 and not behind_any) or behind_all
            full = count == area and not behind_any
            if empty:
                undecided[m] = False
                full_all[m] = False
                break
            if not full:
                full_all[m] = False
    return undecided, full_all


@njit(cache=True)
def octree_levels(lo, n, leaf, L, Rs, ts, Ks, dists, has_dist, sizes, tables):
    """``carve.carve``'s octree refinement from level L down to 1 in one call: (leaves of the cubes found
    full in every view (F, 3), the cubes left undecided at leaf size (M, 3)), int64 cell indices.

    Per level, as the numpy loop: drop cubes wholly past the bounds, corners lo + (cube * s) * leaf and
    edges (min(cube * s + s, n) - cube * s) * leaf (the same float operations), ``cube_states``, the full
    cubes' leaves inside the bounds kept, the mixed cubes split in 8 (``carve._CORNERS`` order)."""
    cubes = np.zeros((1, 3), dtype=np.int64)
    full_parts = []
    for level in range(L, -1, -1):
        s = np.int64(1) << level
        M = 0
        for c in range(cubes.shape[0]):
            if cubes[c, 0] * s < n[0] and cubes[c, 1] * s < n[1] and cubes[c, 2] * s < n[2]:
                cubes[M] = cubes[c]
                M += 1
        cubes = cubes[:M]
        if M == 0 or level == 0:
            break
        lo_w = np.empty((M, 3))
        ext = np.empty((M, 3))
        for c in range(M):
            for a in range(3):
                li = cubes[c, a] * s
                lo_w[c, a] = lo[a] + li * leaf
                ext[c, a] = (min(li + s, n[a]) - li) * leaf
        undecided, full_all = cube_states(lo_w, ext, Rs, ts, Ks, dists, has_dist, sizes, tables)
        nf = 0
        nm = 0
        for c in range(M):
            if full_all[c]:
                nf += (min(s, n[0] - cubes[c, 0] * s) * min(s, n[1] - cubes[c, 1] * s)
                       * min(s, n[2] - cubes[c, 2] * s))
            elif undecided[c]:
                nm += 1
        leaves = np.empty((nf, 3), dtype=np.int64)
        q = 0
        children = np.empty((8 * nm, 3), dtype=np.int64)
        r = 0
        for c in range(M):
            i0, j0, k0 = cubes[c, 0] * s, cubes[c, 1] * s, cubes[c, 2] * s
            if full_all[c]:
                for i in range(i0, min(i0 + s, n[0])):
                    for j in range(j0, min(j0 + s, n[1])):
                        for k in range(k0, min(k0 + s, n[2])):
                            leaves[q, 0], leaves[q, 1], leaves[q, 2] = i, j, k
                            q += 1
            elif undecided[c]:
                for corner in range(8):
                    children[r, 0] = 2 * cubes[c, 0] + ((corner >> 2) & 1)
                    children[r, 1] = 2 * cubes[c, 1] + ((corner >> 1) & 1)
                    children[r, 2] = 2 * cubes[c, 2] + (corner & 1)
                    r += 1
        full_parts.append(leaves)
        cubes = children
    total = 0
    for part in full_parts:
        total += part.shape[0]
    full = np.empty((total, 3), dtype=np.int64)
    q = 0
    for part in full_parts:
        full[q:q + part.shape[0]] = part
        q += part.shape[0]
    return full, cubes


@njit(cache=True)
def lex_sorted(ijk):
    """(N, 3) int32 distinct cells in lexicographic (i, j, k) order (``VoxelGrid.sorted``'s order): three
    stable counting sorts (by k, then j, then i), linear in N where the argsort is N log N."""
    N = ijk.shape[0]
    cur = ijk.copy()
    nxt = np.empty_like(ijk)
    for a in (2, 1, 0):
        lo, hi = 0, -1
        if N:
            lo, hi = ijk[0, a], ijk[0, a]
        for r in range(N):
            lo, hi = min(lo, ijk[r, a]), max(hi, ijk[r, a])
        start = np.zeros(hi - lo + 2, dtype=np.int64)
        for r in range(N):
            start[cur[r, a] - lo + 1] += 1
        for b in range(1, start.shape[0]):
            start[b] += start[b - 1]
        for r in range(N):
            q = start[cur[r, a] - lo]
            start[cur[r, a] - lo] = q + 1
            nxt[q] = cur[r]
        cur, nxt = nxt, cur
    return cur


@njit(cache=True)
def centres_in_mask(pc, K, dist, has_dist, mask):
    """(N,) bool: camera-frame points pc (N, 3) in front of the camera whose pixel (nearest pixel centre)
    is silhouette: ``carve._centres_inside`` after its ``to_camera``, the same operations per point."""
    H, W = mask.shape
    out = np.zeros(pc.shape[0], dtype=np.bool_)
    for i in range(pc.shape[0]):
        z = pc[i, 2]
        if not z > 0:
            continue
        u, v = _to_pixels(pc[i, 0] / z, pc[i, 1] / z, K, dist, has_dist)
        col = np.floor(u + 0.5)
        row = np.floor(v + 0.5)
        if col >= 0 and col < W and row >= 0 and row < H:
            out[i] = mask[np.int64(row), np.int64(col)]
    return out


@njit(cache=True, inline="always")
def _bone_rotation(R, x, y, z):
    """R (3, 3) = Rodrigues of the axis-angle (x, y, z) (``models.rotations.rotvec_to_matrix``)."""
    th = math.sqrt(x * x + y * y + z * z)
    if th < 1e-8:
        sa = 1.0 - th * th / 6.0
        cb = 0.5 - th * th / 24.0
    else:
        sa = math.sin(th) / th
        cb = (1.0 - math.cos(th)) / (th * th)
    # R = I + sa K + cb K^2, K the cross-product matrix of (x, y, z)
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    R[0, 0] = 1.0 - cb * (yy + zz)
    R[1, 1] = 1.0 - cb * (xx + zz)
    R[2, 2] = 1.0 - cb * (xx + yy)
    R[0, 1] = -sa * z + cb * xy
    R[1, 0] = sa * z + cb * xy
    R[0, 2] = sa * y + cb * xz
    R[2, 0] = -sa * y + cb * xz
    R[1, 2] = -sa * x + cb * yz
    R[2, 1] = sa * x + cb * yz


@njit(cache=True)
def _local_rotations(prm, rot, free_index):
    """rot (31, 3, 3): identity, then each rotated bone's (root, free bones) Rodrigues of prm (N_PARAMS,)."""
    for i in range(rot.shape[0]):
        for r in range(3):
            for c in range(3):
                rot[i, r, c] = 1.0 if r == c else 0.0
    for k in range(free_index.shape[0] + 1):
        o = 3 + 3 * k
        _bone_rotation(rot[0 if k == 0 else free_index[k - 1]], prm[o], prm[o + 1], prm[o + 2])


@njit(cache=True)
def _chain(prm, rot, G, stack, rest_heads, offsets, parents):
    """World rotations G (31, 3, 3) and [heads; tails] stack (62, 3) from local rotations and the root."""
    nb = rest_heads.shape[0]
    G[0] = rot[0]
    for a in range(3):
        stack[0, a] = prm[a]
    for i in range(1, nb):
        p = parents[i]
        Gp = G[p]
        Ri = rot[i]
        for r in range(3):
            for c in range(3):
                G[i, r, c] = Gp[r, 0] * Ri[0, c] + Gp[r, 1] * Ri[1, c] + Gp[r, 2] * Ri[2, c]
        d0 = rest_heads[i, 0] - rest_heads[p, 0]
        d1 = rest_heads[i, 1] - rest_heads[p, 1]
        d2 = rest_heads[i, 2] - rest_heads[p, 2]
        for r in range(3):
            stack[i, r] = stack[p, r] + Gp[r, 0] * d0 + Gp[r, 1] * d1 + Gp[r, 2] * d2
    for i in range(nb):
        Gi = G[i]
        for r in range(3):
            stack[nb + i, r] = (stack[i, r] + Gi[r, 0] * offsets[i, 0] + Gi[r, 1] * offsets[i, 1]
                                + Gi[r, 2] * offsets[i, 2])


@njit(cache=True)
def pose_batch(params, rest_heads, offsets, parents, free_index):
    """Forward kinematics of the skeleton fit for B parameter vectors at once (the Jacobian's batch).

    params (B, 6 + 3F): root translation, root axis-angle, one axis-angle per free bone (free_index);
    rest_heads (31, 3); offsets (31, 3) = rest tails - heads; parents (31,) (parent before child).
    Returns (G (B, 31, 3, 3) world rotations, stack (B, 62, 3) [heads; tails], rot (B, 31, 3, 3) local):
    ``SkeletonFitter.pose`` with Rodrigues (``models.rotations.rotvec_to_matrix``) and
    ``models.skeleton.global_transforms`` in one compiled loop.
    """
    B = params.shape[0]
    nb = rest_heads.shape[0]
    rot = np.empty((B, nb, 3, 3))
    G = np.empty((B, nb, 3, 3))
    stack = np.empty((B, 2 * nb, 3))
    for b in range(B):
        _local_rotations(params[b], rot[b], free_index)
        _chain(params[b], rot[b], G[b], stack[b], rest_heads, offsets, parents)
    return G, stack, rot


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
    """Weighted Laplacian-kernel mean-shift of ``models.meanshift.mean_shift``, one part at a time.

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
def fit_residuals(params, stack, part_refs, part_w, centres, sw, cyl_refs, pairs, radii, frames, limits, ref,
                  a3, a4, damp, intersect, with_limits):
    """``SkeletonFitter._residuals`` for a batch (B, N_PARAMS) whose kinematics ``stack`` (B, 62, 3) is
    known: the same terms, in the same order, with the same operation order per value.

    Data: part p's target is part_w[p, 0] stack[part_refs[p, 0]] + part_w[p, 1] stack[part_refs[p, 1]]
    (weights 1 / 0, or 0.5 / 0.5: exactly the averaging matrix product, whose other terms are zeros).
    Intersection: closest points of the cylinder axes (``skeleton_fit._closest_params``), hinge on the
    tapered radii; limits: hinge on each bone's (flexion, abduction, twist); damping on the bones."""
    B = stack.shape[0]
    P = part_refs.shape[0]
    F = ref.shape[0]
    NP = pairs.shape[0] if intersect else 0
    NL = 3 * F if with_limits else 0
    out = np.empty((B, 3 * P + NP + NL + 3 * F))
    for b in range(B):
        for p in range(P):
            k1, k2 = part_refs[p, 0], part_refs[p, 1]
            for a in range(3):
                v = part_w[p, 0] * stack[b, k1, a] + part_w[p, 1] * stack[b, k2, a]
                out[b, 3 * p + a] = (v - centres[p, a]) * sw[p]
        o = 3 * P
        for q in range(NP):
            i, j = pairs[q, 0], pairs[q, 1]
            p1, q1 = stack[b, cyl_refs[i, 0]], stack[b, cyl_refs[i, 1]]
            p2, q2 = stack[b, cyl_refs[j, 0]], stack[b, cyl_refs[j, 1]]
            # (scalars, not 3-vectors: no allocation per pair; the same operations)
            d10, d11, d12 = q1[0] - p1[0], q1[1] - p1[1], q1[2] - p1[2]
            d20, d21, d22 = q2[0] - p2[0], q2[1] - p2[1], q2[2] - p2[2]
            r0, r1, r2 = p1[0] - p2[0], p1[1] - p2[1], p1[2] - p2[2]
            d1 = (d10, d11, d12)
            d2 = (d20, d21, d22)
            aa = (d10 * d10 + d11 * d11 + d12 * d12) + 1e-12
            e = (d20 * d20 + d21 * d21 + d22 * d22) + 1e-12
            f = d20 * r0 + d21 * r1 + d22 * r2
            c = d10 * r0 + d11 * r1 + d12 * r2
            bb = d10 * d20 + d11 * d21 + d12 * d22
            den = aa * e - bb * bb
            s = min(max((bb * f - c * e) / max(den, 1e-12), 0.0), 1.0) if den > 1e-12 else 0.0
            t = (bb * s + f) / e
            t_c = min(max(t, 0.0), 1.0)
            if t != t_c:
                s = min(max((bb * t_c - c) / aa, 0.0), 1.0)
            dist2 = 0.0
            for a in range(3):
                g = p1[a] + s * d1[a] - p2[a] - t_c * d2[a]
                dist2 += g * g
            R1 = radii[i, 0] + s * (radii[i, 1] - radii[i, 0])
            R2 = radii[j, 0] + t_c * (radii[j, 1] - radii[j, 0])
            out[b, o + q] = a3 * max(0.0, R1 + R2 - math.sqrt(dist2))
        o += NP
        for n in range(F if with_limits else 0):
            for i in range(3):
                comp = 0.0
                for j in range(3):
                    comp += frames[n, i, j] * params[b, 6 + 3 * n + j]
                over = max(0.0, comp - limits[n, i, 1]) + max(0.0, limits[n, i, 0] - comp)
                out[b, o + 3 * n + i] = a4 * over
        o += NL
        for n in range(F):
            for j in range(3):
                out[b, o + 3 * n + j] = damp * (params[b, 6 + 3 * n + j] - ref[n, j])
    return out


@intrinsic
def _prefetch(typingctx, arr, idx):
    """Hint the CPU to load the cache line of ``arr.ravel()[idx]`` (LLVM's prefetch: read, keep in all
    levels); no effect on results. The forest's walk issues it for a lane's next node, so the load
    overlaps the other lanes' steps instead of stalling when the lane comes round again."""
    def codegen(context, builder, signature, args):
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        i8p = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32]),
                                            "llvm.prefetch.p0i8")
        ptr = builder.bitcast(builder.gep(ary.data, [args[1]]), i8p)
        builder.call(fn, [ptr, ir.Constant(i32, 0), ir.Constant(i32, 3), ir.Constant(i32, 1)])
        return context.get_dummy_value()

    return types.void(arr, idx), codegen


@njit(cache=True, nogil=True)
def forest_accumulate(X, words, thr, e16, e32, roots, out, block, rows_per_pass, shift, cbits, wide):
    """out[i] += leaf value of row i in every tree of a ``models.forest.FlatForest`` table.

    words / thr / e16 / e32: the table's flat uint32 / float32 / uint16 / int32 views (slot s is words
    2s, 2s + 1). ``rows_per_pass`` rows (64: 400 kB of shape contexts, in L2) walk every tree before the
    next rows start; each row adds its trees in tree order, so the sums are scikit-learn's. (All rows per
    tree keeps a tree in cache but streams every row's features from memory per tree: slower on a
    frame's rows, whose neighbours are neighbouring voxels with similar paths.) ``block`` lanes walk a
    tree at once, one step each in turn, each prefetching its next node: a walk is a chain of dependent
    loads from a table of MBs, so the lanes' loads overlap; a lane whose row reached its leaf adds it and
    takes the next row (no lane idles while a deeper row finishes). Indices are unsigned (no negative
    index wraparound in the loop)."""
    n, D = X.shape
    Xf = X.reshape(-1)
    lane_node = np.empty(block, np.uint64)
    lane_row = np.empty(block, np.int64)
    one, two, four = np.uint64(1), np.uint64(2), np.uint64(4)
    fmask = np.uint64((1 << (shift - 1)) - 1)
    ushift, nbit = np.uint64(shift), np.uint64(shift - 1)
    cmask = (1 << cbits) - 1
    for r0 in range(0, n, rows_per_pass):
        r1 = min(n, r0 + rows_per_pass)
        for t in range(roots.shape[0]):
            root = np.uint64(roots[t])
            nxt_row = r0
            active = 0
            for k in range(block):
                if nxt_row < r1:
                    lane_row[k] = nxt_row
                    lane_node[k] = root
                    nxt_row += 1
                    active += 1
                else:
                    lane_row[k] = -1
            while active > 0:
                for k in range(block):
                    r = lane_row[k]
                    if r < 0:
                        continue
                    nd = lane_node[k]
                    meta = np.uint64(words[two * nd + one])
                    delta = meta >> ushift
                    if delta == 0:                          # at its leaf: add it, take the next row
                        den = np.float64(np.int32(words[two * nd]))
                        if wide:
                            b = two * nd + two
                            for j in range(b, b + meta):
                                e = np.int64(e32[j])
                                out[r, e & cmask] += np.float64(e >> cbits) / den
                        else:
                            b = four * nd + four
                            for j in range(b, b + meta):
                                e = np.int64(e16[j])
                                out[r, e & cmask] += np.float64(e >> cbits) / den
                        if nxt_row < r1:
                            lane_row[k] = nxt_row
                            lane_node[k] = root
                            nxt_row += 1
                        else:
                            lane_row[k] = -1
                            active -= 1
                        continue
                    x = Xf[np.uint64(r * D) + (meta & fmask)]
                    # branch-free: right if x > t, or x is NaN and missing values go right
                    go = (x > thr[two * nd]) | ((x != x) & (((meta >> nbit) & one) == 0))
                    nd = nd + one + np.uint64(go) * (delta - one)
                    lane_node[k] = nd
                    _prefetch(words, two * nd)


@njit(cache=True, nogil=True)
def forest_layout(left, right, size, roots, n_nodes):
    """Depth-first slot of every node (left subtree first, node ``size`` slots long) and each tree's
    depth, for ``models.forest.FlatForest``: a node's left child is then its next slot.

    Returns (pos (N,) slot or -1 if unreachable, depth (T,), total slots), or total = -1 when a node is
    reached twice (the trees are not trees)."""
    pos = np.full(n_nodes, -1, np.int64)
    depth = np.zeros(roots.shape[0], np.int64)
    stack = np.empty(n_nodes + 1, np.int64)
    lvl = np.empty(n_nodes + 1, np.int64)
    cur = 0
    for t in range(roots.shape[0]):
        stack[0], lvl[0] = roots[t], 0
        sp = 1
        while sp > 0:
            sp -= 1
            nd, d = stack[sp], lvl[sp]
            if pos[nd] >= 0 or sp + 2 > n_nodes + 1:
                return pos, depth, -1
            pos[nd] = cur
            cur += size[nd]
            if left[nd] < 0:
                depth[t] = max(depth[t], d)
                continue
            stack[sp], lvl[sp] = right[nd], d + 1
            stack[sp + 1], lvl[sp + 1] = left[nd], d + 1
            sp += 2
    return pos, depth, cur


# -- Levenberg-Marquardt: MINPACK's lmder (Moré 1978, as scipy's ``least_squares(method="lm")`` runs it) -----
# The fit's problems are small (<= 224 residuals x 66 parameters) and take ~10 iterations, so scipy's
# per-call machinery and the Python callbacks cost as much as the algebra; here the solver, its
# forward-difference Jacobian and the residuals are one compiled call. Same algorithm, same order of
# operations (``a`` (m, n) is MINPACK's fjac).

_EPSMCH = 2.220446049250313e-16
_DWARF = 2.2250738585072014e-308


@njit(cache=True)
def _enorm(x):
    """MINPACK's enorm: the Euclidean norm, summed in three magnitude ranges against over/underflow."""
    rdwarf, rgiant = 3.834e-20, 1.304e19
    s1 = s2 = s3 = x1max = x3max = 0.0
    n = x.shape[0]
    agiant = rgiant / n
    for i in range(n):
        xabs = abs(x[i])
        if xabs > rdwarf and xabs < agiant:
            s2 += xabs * xabs
        elif xabs > rdwarf:
            if xabs > x1max:
                s1 = 1.0 + s1 * (x1max / xabs) ** 2
                x1max = xabs
            else:
                s1 += (xabs / x1max) ** 2
        else:
            if xabs > x3max:
                s3 = 1.0 + s3 * (x3max / xabs) ** 2
                x3max = xabs
            elif xabs != 0.0:
                s3 += (xabs / x3max) ** 2
    if s1 != 0.0:
        return x1max * math.sqrt(s1 + (s2 / x1max) / x1max)
    if s2 != 0.0:
        if s2 >= x3max:
            return math.sqrt(s2 * (1.0 + (x3max / s2) * (x3max * s2)))
        return math.sqrt(x3max * ((s2 / x3max) + (x3max * s2)))
    return x3max * math.sqrt(s3)


@njit(cache=True)
def _qrfac(a, ipvt, rdiag, acnorm, wa, s):
    """MINPACK qrfac with column pivoting on a (m, n): Householder QR in place. The dot products of
    column j with every later column run together (i outer, column inner: each sum still adds its
    terms in MINPACK's order, so the loops vectorise across columns without changing a bit)."""
    m, n = a.shape
    for j in range(n):
        acnorm[j] = _enorm(a[:, j])
        rdiag[j] = acnorm[j]
        wa[j] = rdiag[j]
        ipvt[j] = j
    for j in range(min(m, n)):
        kmax = j
        for k in range(j, n):
            if rdiag[k] > rdiag[kmax]:
                kmax = k
        if kmax != j:
            for i in range(m):
                temp = a[i, j]
                a[i, j] = a[i, kmax]
                a[i, kmax] = temp
            rdiag[kmax] = rdiag[j]
            wa[kmax] = wa[j]
            k = ipvt[j]
            ipvt[j] = ipvt[kmax]
            ipvt[kmax] = k
        ajnorm = _enorm(a[j:, j])
        if ajnorm != 0.0:
            if a[j, j] < 0.0:
                ajnorm = -ajnorm
            for i in range(j, m):
                a[i, j] = a[i, j] / ajnorm
            a[j, j] = a[j, j] + 1.0
            # (slices from 0: indices the compiler knows are not negative, so it vectorises)
            nk = n - j - 1
            sk = s[j + 1:]
            sk[:] = 0.0
            for i in range(j, m):
                aij = a[i, j]
                row = a[i, j + 1:]
                for u in range(nk):
                    sk[u] = sk[u] + aij * row[u]
            ajj = a[j, j]
            for u in range(nk):
                sk[u] = sk[u] / ajj
            for i in range(j, m):
                aij = a[i, j]
                row = a[i, j + 1:]
                for u in range(nk):
                    row[u] = row[u] - sk[u] * aij
            for k in range(j + 1, n):
                if rdiag[k] != 0.0:
                    temp = a[j, k] / rdiag[k]
                    rdiag[k] = rdiag[k] * math.sqrt(max(0.0, 1.0 - temp * temp))
                    if 0.05 * (rdiag[k] / wa[k]) ** 2 <= _EPSMCH:
                        rdiag[k] = _enorm(a[j + 1:, k])
                        wa[k] = rdiag[k]
        rdiag[j] = -ajnorm


@njit(cache=True)
def _qrsolv(r, ipvt, diag, qtb, x, sdiag, wa):
    """MINPACK qrsolv: solve (J; D) x ~ (b; 0) given the QR of J (r (>= n, n), MINPACK's layout)."""
    n = diag.shape[0]
    for j in range(n):
        for i in range(j, n):
            r[i, j] = r[j, i]
        x[j] = r[j, j]
        wa[j] = qtb[j]
    for j in range(n):
        l = ipvt[j]
        if diag[l] != 0.0:
            for k in range(j, n):
                sdiag[k] = 0.0
            sdiag[j] = diag[l]
            qtbpj = 0.0
            for k in range(j, n):
                if sdiag[k] == 0.0:
                    continue
                if abs(r[k, k]) < abs(sdiag[k]):
                    cotan = r[k, k] / sdiag[k]
                    sin = 0.5 / math.sqrt(0.25 + 0.25 * cotan * cotan)
                    cos = sin * cotan
                else:
                    tan = sdiag[k] / r[k, k]
                    cos = 0.5 / math.sqrt(0.25 + 0.25 * tan * tan)
                    sin = cos * tan
                r[k, k] = cos * r[k, k] + sin * sdiag[k]
                temp = cos * wa[k] + sin * qtbpj
                qtbpj = -sin * wa[k] + cos * qtbpj
                wa[k] = temp
                for i in range(k + 1, n):
                    temp = cos * r[i, k] + sin * sdiag[i]
                    sdiag[i] = -sin * r[i, k] + cos * sdiag[i]
                    r[i, k] = temp
        sdiag[j] = r[j, j]
        r[j, j] = x[j]
    nsing = n
    for j in range(n):
        if sdiag[j] == 0.0 and nsing == n:
            nsing = j
        if nsing < n:
            wa[j] = 0.0
    for k in range(nsing):
        j = nsing - k - 1
        t = 0.0
        for i in range(j + 1, nsing):
            t = t + r[i, j] * wa[i]
        wa[j] = (wa[j] - t) / sdiag[j]
    for j in range(n):
        x[ipvt[j]] = wa[j]


@njit(cache=True)
def _lmpar(r, ipvt, diag, qtb, delta, par, x, sdiag, wa1, wa2):
    """MINPACK lmpar: the Levenberg-Marquardt parameter for the trust radius delta; x the step."""
    n = diag.shape[0]
    nsing = n
    for j in range(n):
        wa1[j] = qtb[j]
        if r[j, j] == 0.0 and nsing == n:
            nsing = j
        if nsing < n:
            wa1[j] = 0.0
    for k in range(nsing):
        j = nsing - k - 1
        wa1[j] = wa1[j] / r[j, j]
        temp = wa1[j]
        for i in range(j):
            wa1[i] = wa1[i] - r[i, j] * temp
    for j in range(n):
        x[ipvt[j]] = wa1[j]
    it = 0
    for j in range(n):
        wa2[j] = diag[j] * x[j]
    dxnorm = _enorm(wa2)
    fp = dxnorm - delta
    if fp <= 0.1 * delta:
        return 0.0
    parl = 0.0
    if nsing >= n:
        for j in range(n):
            l = ipvt[j]
            wa1[j] = diag[l] * (wa2[l] / dxnorm)
        for j in range(n):
            t = 0.0
            for i in range(j):
                t = t + r[i, j] * wa1[i]
            wa1[j] = (wa1[j] - t) / r[j, j]
        temp = _enorm(wa1)
        parl = ((fp / delta) / temp) / temp
    for j in range(n):
        t = 0.0
        for i in range(j + 1):
            t = t + r[i, j] * qtb[i]
        wa1[j] = t / diag[ipvt[j]]
    gnorm = _enorm(wa1)
    paru = gnorm / delta
    if paru == 0.0:
        paru = _DWARF / min(delta, 0.1)
    par = max(par, parl)
    par = min(par, paru)
    if par == 0.0:
        par = gnorm / dxnorm
    while True:
        it += 1
        if par == 0.0:
            par = max(_DWARF, 0.001 * paru)
        temp = math.sqrt(par)
        for j in range(n):
            wa1[j] = temp * diag[j]
        _qrsolv(r, ipvt, wa1, qtb, x, sdiag, wa2)
        for j in range(n):
            wa2[j] = diag[j] * x[j]
        dxnorm = _enorm(wa2)
        temp = fp
        fp = dxnorm - delta
        if abs(fp) <= 0.1 * delta or (parl == 0.0 and fp <= temp and temp < 0.0) or it == 10:
            break
        for j in range(n):
            l = ipvt[j]
            wa1[j] = diag[l] * (wa2[l] / dxnorm)
        for j in range(n):
            wa1[j] = wa1[j] / sdiag[j]
            temp = wa1[j]
            for i in range(j + 1, n):
                wa1[i] = wa1[i] - r[i, j] * temp
        temp = _enorm(wa1)
        parc = ((fp / delta) / temp) / temp
        if fp > 0.0:
            parl = max(parl, par)
        if fp < 0.0:
            paru = min(paru, par)
        par = max(parl, par + parc)
    return par


@njit(cache=True)
def _fit_batch(x, base, free, h, rest_heads, offsets, parents, free_index, centres, sw, fit_args, flags):
    """Residuals (B, M) of the parameter vectors ``base`` with ``free`` set to x[0] and, when h > 0,
    one forward-difference step h on each free parameter in turn (rows 1 ..)."""
    nf = free.shape[0]
    B = nf + 1 if h > 0 else 1
    nb = rest_heads.shape[0]
    P = np.empty((B, base.shape[0]))
    for b in range(B):
        P[b] = base
        for k in range(nf):
            P[b, free[k]] = x[k]
        if b > 0:
            P[b, free[b - 1]] = x[b - 1] + h
    # ``pose_batch(P)[1]``, with each step's local rotations those of row 0 but for the one bone whose
    # parameter moved (the same Rodrigues per bone, so the same bits, at 1 sin / cos per row, not 21)
    stack = np.empty((B, 2 * nb, 3))
    rot0 = np.empty((nb, 3, 3))
    rot = np.empty((nb, 3, 3))
    G = np.empty((nb, 3, 3))
    _local_rotations(P[0], rot0, free_index)
    for b in range(B):
        rot[:] = rot0
        if b > 0 and free[b - 1] >= 3:
            o = 3 + 3 * ((free[b - 1] - 3) // 3)
            _bone_rotation(rot[0 if o == 3 else free_index[(o - 3) // 3 - 1]], P[b, o], P[b, o + 1], P[b, o + 2])
        _chain(P[b], rot, G, stack[b], rest_heads, offsets, parents)
    part_refs, part_w, cyl_refs, pairs, radii, frames, limits, ref, joint_refs, occ, pts, starts, shape, geom = \
        fit_args
    a3, a4, damp = flags[0], flags[1], flags[2]
    r = fit_residuals(P, stack, part_refs, part_w, centres, sw, cyl_refs, pairs, radii, frames, limits, ref,
                      a3, a4, damp, flags[3] != 0.0, flags[4] != 0.0)
    if flags[5] == 0.0:
        return r
    # the containment term (``SkeletonFitter._residuals``' "hull"): sqrt(alpha_hull) x metres outside
    m0, J = r.shape[1], joint_refs.shape[0]
    out = np.empty((B, m0 + J))
    out[:, :m0] = r
    for b in range(B):
        for j in range(J):
            q = joint_refs[j]
            out[b, m0 + j] = flags[5] * hull_outside(stack[b, q, 0], stack[b, q, 1], stack[b, q, 2], occ, pts,
                                                     starts, shape, geom)
    return out


@njit(cache=True)
def hull_lookup(ijk, origin, size, tol, bucket_cells, margin):
    """``models.hull_distance.HullDistance.lookup``'s arrays from the hull's cells (N, 3): the occupancy of
    its box grown by one cell, its surface voxel centres (cells with an empty face neighbour) in bucket
    order (voxel order within a bucket), the bucket starts, the bucket grid's shape and the geometry."""
    n = ijk.shape[0]
    lo = np.empty(3, np.int64)
    hi = np.empty(3, np.int64)
    for a in range(3):
        lo[a], hi[a] = ijk[0, a], ijk[0, a]
    for v in range(n):
        for a in range(3):
            lo[a] = min(lo[a], ijk[v, a])
            hi[a] = max(hi[a], ijk[v, a])
    occ = np.zeros((hi[0] - lo[0] + 3, hi[1] - lo[1] + 3, hi[2] - lo[2] + 3), np.uint8)
    for v in range(n):
        occ[ijk[v, 0] - lo[0] + 1, ijk[v, 1] - lo[1] + 1, ijk[v, 2] - lo[2] + 1] = 1
    surf = np.zeros(n, np.bool_)
    cen = np.empty((n, 3))
    cmin = np.full(3, np.inf)
    cmax = np.full(3, -np.inf)
    m = 0
    for v in range(n):
        i, j, k = ijk[v, 0] - lo[0] + 1, ijk[v, 1] - lo[1] + 1, ijk[v, 2] - lo[2] + 1
        if (occ[i - 1, j, k] and occ[i + 1, j, k] and occ[i, j - 1, k] and occ[i, j + 1, k]
                and occ[i, j, k - 1] and occ[i, j, k + 1]):
            continue
        surf[v] = True
        for a in range(3):
            c = origin[a] + (ijk[v, a] + 0.5) * size
            cen[m, a] = c
            cmin[a] = min(cmin[a], c)
            cmax[a] = max(cmax[a], c)
        m += 1
    edge = bucket_cells * size
    shape = np.empty(3, np.int64)
    for a in range(3):
        cmin[a] -= margin
        shape[a] = max(int(math.ceil((cmax[a] + margin - cmin[a]) / edge)), 1)
    nb = shape[0] * shape[1] * shape[2]
    flat = np.empty(m, np.int64)
    starts = np.zeros(nb + 1, np.int64)
    for q in range(m):
        f = 0
        for a in range(3):
            b = min(max(int(math.floor((cen[q, a] - cmin[a]) / edge)), 0), shape[a] - 1)
            f = f * shape[a] + b
        flat[q] = f
        starts[f + 1] += 1
    for f in range(nb):
        starts[f + 1] += starts[f]
    pts = np.empty((m, 3))
    fill = starts[:nb].copy()
    for q in range(m):
        pts[fill[flat[q]]] = cen[q]
        fill[flat[q]] += 1
    geom = np.zeros(11)
    geom[0], geom[1], geom[2] = size, tol, edge
    for a in range(3):
        geom[3 + a] = cmin[a]
        geom[6 + a] = origin[a] + (lo[a] - 1) * size
    return occ, pts, starts, shape, geom


@njit(cache=True)
def hull_outside(px, py, pz, occ, pts, starts, shape, geom):
    """``models.hull_distance.HullDistance`` of one point from its ``lookup()`` arrays: 0 when the point's
    cell is occupied, else the distance to the nearest surface voxel centre (the nearest of all voxel
    centres, for a point outside) less the tolerance, floored at 0. Buckets are searched ring by ring
    around the point's (clamped) bucket until the next ring cannot hold a nearer centre."""
    size, tol, edge = geom[0], geom[1], geom[2]
    i = int(math.floor((px - geom[6]) / size))
    j = int(math.floor((py - geom[7]) / size))
    k = int(math.floor((pz - geom[8]) / size))
    if 0 <= i < occ.shape[0] and 0 <= j < occ.shape[1] and 0 <= k < occ.shape[2] and occ[i, j, k]:
        return 0.0
    if pts.shape[0] == 0:
        return 0.0
    nx, ny, nz = shape[0], shape[1], shape[2]
    bx = min(max(int(math.floor((px - geom[3]) / edge)), 0), nx - 1)
    by = min(max(int(math.floor((py - geom[4]) / edge)), 0), ny - 1)
    bz = min(max(int(math.floor((pz - geom[5]) / edge)), 0), nz - 1)
    best = np.inf
    for r in range(max(nx, ny, nz) + 1):
        for a in range(max(bx - r, 0), min(bx + r, nx - 1) + 1):
            for b in range(max(by - r, 0), min(by + r, ny - 1) + 1):
                rim = abs(a - bx) == r or abs(b - by) == r
                for c in range(max(bz - r, 0), min(bz + r, nz - 1) + 1):
                    if not rim and abs(c - bz) != r:
                        continue
                    f = (a * ny + b) * nz + c
                    for q in range(starts[f], starts[f + 1]):
                        dx, dy, dz = px - pts[q, 0], py - pts[q, 1], pz - pts[q, 2]
                        d2 = dx * dx + dy * dy + dz * dz
                        if d2 < best:
                            best = d2
        # a bucket r + 1 rings out is >= r edges from the (clamped) point; clamping into the grid's box
        # only brings a point nearer to everything in it
        if best <= (r * edge) ** 2:
            break
    return max(math.sqrt(best) - tol, 0.0)


@njit(cache=True)
def lm_fit(x0, base, free, rest_heads, offsets, parents, free_index, centres, sw, fit_args, flags, ftol, xtol,
           gtol, maxfev, factor, h):
    """``scipy.optimize.least_squares(fun, x0, jac, method="lm", ftol, xtol, gtol, max_nfev=maxfev)`` of the
    skeleton fit's residuals (``fit_residuals`` of ``base`` with ``free`` set to x), its Jacobian the fit's
    forward difference (step h, one batch): MINPACK's lmder with ``diag`` from the Jacobian's column norms
    (scipy's default ``x_scale="jac"``) and factor 100. Returns (x, cost = 0.5 |f|^2, nfev)."""
    n = x0.shape[0]
    x = x0.copy()
    fvec = _fit_batch(x, base, free, 0.0, rest_heads, offsets, parents, free_index, centres, sw, fit_args, flags)[0]
    m = fvec.shape[0]
    nfev = 1
    fnorm = _enorm(fvec)
    par = 0.0
    it = 1
    a = np.empty((m, n))
    ipvt = np.empty(n, np.int64)
    diag, qtf = np.empty(n), np.empty(n)
    wa1, wa2, wa3, wa4, wa5 = np.empty(n), np.empty(n), np.empty(n), np.empty(m), np.empty(n)
    delta = xnorm = 0.0
    done = False
    while not done:
        r = _fit_batch(x, base, free, h, rest_heads, offsets, parents, free_index, centres, sw, fit_args, flags)
        for i in range(m):
            for j in range(n):
                a[i, j] = (r[1 + j, i] - r[0, i]) / h
        _qrfac(a, ipvt, wa1, wa2, wa3, wa5)
        if it == 1:
            for j in range(n):
                diag[j] = wa2[j] if wa2[j] != 0.0 else 1.0
            for j in range(n):
                wa3[j] = diag[j] * x[j]
            xnorm = _enorm(wa3)
            delta = factor * xnorm
            if delta == 0.0:
                delta = factor
        for i in range(m):
            wa4[i] = fvec[i]
        for j in range(n):
            if a[j, j] != 0.0:
                s = 0.0
                for i in range(j, m):
                    s = s + a[i, j] * wa4[i]
                temp = -s / a[j, j]
                for i in range(j, m):
                    wa4[i] = wa4[i] + a[i, j] * temp
            a[j, j] = wa1[j]
            qtf[j] = wa4[j]
        gnorm = 0.0
        if fnorm != 0.0:
            for j in range(n):
                l = ipvt[j]
                if wa2[l] != 0.0:
                    s = 0.0
                    for i in range(j + 1):
                        s = s + a[i, j] * (qtf[i] / fnorm)
                    gnorm = max(gnorm, abs(s / wa2[l]))
        if gnorm <= gtol:
            break
        for j in range(n):
            diag[j] = max(diag[j], wa2[j])
        while True:
            par = _lmpar(a, ipvt, diag, qtf, delta, par, wa1, wa2, wa3, wa5)
            for j in range(n):
                wa1[j] = -wa1[j]
                wa2[j] = x[j] + wa1[j]
                wa3[j] = diag[j] * wa1[j]
            pnorm = _enorm(wa3)
            if it == 1:
                delta = min(delta, pnorm)
            f1 = _fit_batch(wa2, base, free, 0.0, rest_heads, offsets, parents, free_index, centres, sw, fit_args,
                            flags)[0]
            nfev += 1
            fnorm1 = _enorm(f1)
            actred = -1.0
            if 0.1 * fnorm1 < fnorm:
                actred = 1.0 - (fnorm1 / fnorm) ** 2
            for j in range(n):
                wa3[j] = 0.0
                temp = wa1[ipvt[j]]
                for i in range(j + 1):
                    wa3[i] = wa3[i] + a[i, j] * temp
            temp1 = _enorm(wa3) / fnorm
            temp2 = (math.sqrt(par) * pnorm) / fnorm
            prered = temp1 ** 2 + temp2 ** 2 / 0.5
            dirder = -(temp1 ** 2 + temp2 ** 2)
            ratio = 0.0
            if prered != 0.0:
                ratio = actred / prered
            if ratio <= 0.25:
                if actred >= 0.0:
                    temp = 0.5
                else:
                    temp = 0.5 * dirder / (dirder + 0.5 * actred)
                if 0.1 * fnorm1 >= fnorm or temp < 0.1:
                    temp = 0.1
                delta = temp * min(delta, pnorm / 0.1)
                par = par / temp
            elif par == 0.0 or ratio >= 0.75:
                delta = pnorm / 0.5
                par = 0.5 * par
            if ratio >= 1e-4:
                for j in range(n):
                    x[j] = wa2[j]
                    wa2[j] = diag[j] * x[j]
                fvec = f1
                xnorm = _enorm(wa2)
                fnorm = fnorm1
                it += 1
            info = 0
            if abs(actred) <= ftol and prered <= ftol and 0.5 * ratio <= 1.0:
                info = 1
            if delta <= xtol * xnorm:
                info = 2
            if (info != 0 or nfev >= maxfev or (abs(actred) <= _EPSMCH and prered <= _EPSMCH and 0.5 * ratio <= 1.0)
                    or delta <= _EPSMCH * xnorm or gnorm <= _EPSMCH):
                done = True
                break
            if ratio >= 1e-4:
                break
    cost = 0.0
    for i in range(m):
        cost += fvec[i] * fvec[i]
    return x, 0.5 * cost, nfev


@njit(cache=True, inline="always")
def _rodrigues(x, y, z):
    """``models.rotations.rotvec_to_matrix`` of one axis-angle (3, 3)."""
    th = math.sqrt(x * x + y * y + z * z)
    if th < 1e-8:
        a, b = 1.0 - th * th / 6.0, 0.5 - th * th / 24.0
    else:
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / (th * th)
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + a * K + b * (K @ K)


@njit(cache=True)
def _align(u, v):
    """``models.rotations.align_rotation``: the smallest rotation taking direction u onto v."""
    a = u / math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
    b = v / math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    axis = np.cross(a, b)
    s = math.sqrt(axis[0] ** 2 + axis[1] ** 2 + axis[2] ** 2)
    c = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, np.array([1.0, 0.0, 0.0]))
        if math.sqrt(perp[0] ** 2 + perp[1] ** 2 + perp[2] ** 2) < 1e-6:
            perp = np.cross(a, np.array([0.0, 1.0, 0.0]))
        perp = math.pi * perp / math.sqrt(perp[0] ** 2 + perp[1] ** 2 + perp[2] ** 2)
        return _rodrigues(perp[0], perp[1], perp[2])
    w = axis / s * math.atan2(s, c)
    return _rodrigues(w[0], w[1], w[2])


@njit(cache=True)
def matrix_rotvec(m):
    """Axis-angle (3,) of a rotation matrix (3, 3): scipy's ``Rotation.from_matrix(m).as_rotvec()``
    (Shepperd's quaternion, then the angle by atan2) for an orthogonal m."""
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    q = np.empty(4)
    choice, best = 3, tr
    for i in range(3):  # argmax over (m00, m11, m22, trace), first maximum
        if m[i, i] > best or (m[i, i] == best and i < choice):
            choice, best = i, m[i, i]
    if choice != 3:
        i = choice
        j = (i + 1) % 3
        k = (j + 1) % 3
        q[i] = 1.0 - tr + 2.0 * m[i, i]
        q[j] = m[j, i] + m[i, j]
        q[k] = m[k, i] + m[i, k]
        q[3] = m[k, j] - m[j, k]
    else:
        q[0] = m[2, 1] - m[1, 2]
        q[1] = m[0, 2] - m[2, 0]
        q[2] = m[1, 0] - m[0, 1]
        q[3] = 1.0 + tr
    q /= math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if q[3] < 0:
        q = -q
    angle = 2.0 * math.atan2(math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2]), q[3])
    if angle <= 1e-3:
        a2 = angle * angle
        scale = 2.0 + a2 / 12.0 + 7.0 * a2 * a2 / 2880.0
    else:
        scale = angle / math.sin(angle / 2.0)
    return scale * q[:3]


@njit(cache=True)
def aim_bones(params, slots, bones, parents_of, child_vecs, targets, rest_heads, offsets, parents, free_index):
    """``SkeletonFitter._aim``: for each aimed free bone in turn (slot k of the parameters, bone index,
    its parent), rotate it so that its child joint (rest offset ``child_vecs[q]`` from its head) points
    at ``targets[q]``, re-posing after each bone. Returns the new (N_PARAMS,) parameters."""
    p = params.copy()
    P = p.reshape(1, -1)
    for q in range(slots.shape[0]):
        G, stack, _ = pose_batch(P, rest_heads, offsets, parents, free_index)
        b = bones[q]
        gp = G[0, parents_of[q]]
        u = gp @ child_vecs[q]
        want = targets[q] - stack[0, b]
        if math.sqrt(want @ want) < 1e-6 or math.sqrt(u @ u) < 1e-6:
            continue
        r = matrix_rotvec(gp.T @ _align(u, want) @ gp)
        k = slots[q]
        p[6 + 3 * k], p[7 + 3 * k], p[8 + 3 * k] = r[0], r[1], r[2]
    return p
