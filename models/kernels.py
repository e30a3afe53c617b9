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
    """(n, D) float32 shape contexts: counts of the pairs i != j in bin r*EA + ea[i, j] of row i,
    r = clip(floor((log r - log_c) * inv), 0, n_r - 1) in float32, divided by float32(n - 1) as the
    reference divides its float32 counts. An index outside the row (the reference's uncapped azimuth -1
    at e = r = 0) lands in the previous row, as in the reference's flat bincount (row 0: dropped)."""
    n = logr.shape[0]
    out = np.empty((n, D), dtype=np.float32)
    cur = np.zeros(D + 1, dtype=np.int32)   # cur[0]: an index -1, which belongs to the previous row
    prev = np.zeros(D + 1, dtype=np.int32)
    top = np.float32(n_r - 1)
    zero = np.float32(0)
    den = np.float32(n - 1)
    k = np.empty(n, dtype=np.int64)
    for i in range(n):
        for j in range(n):  # branch-free, so it vectorises
            v = np.floor((logr[i, j] - log_c) * inv)
            v = max(zero, min(top, v))  # -inf (a duplicate sample, r = 0) -> 0
            k[j] = np.int64(v) * EA + ea[i, j] + 1
        k[i] = -1  # the self-pair
        cur[:] = 0
        for j in range(n):
            if k[j] >= 0:
                cur[k[j]] += 1
        if i > 0:
            prev[D] += cur[0]
            for b in range(D):
                out[i - 1, b] = np.float32(prev[b + 1]) / den
        prev, cur = cur, prev
    for b in range(D):
        out[n - 1, b] = np.float32(prev[b + 1]) / den
    return out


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
    rot = np.zeros((B, nb, 3, 3))
    G = np.empty((B, nb, 3, 3))
    stack = np.empty((B, 2 * nb, 3))
    for b in range(B):
        for i in range(nb):
            rot[b, i, 0, 0] = 1.0
            rot[b, i, 1, 1] = 1.0
            rot[b, i, 2, 2] = 1.0
        for k in range(free_index.shape[0] + 1):
            bone = 0 if k == 0 else free_index[k - 1]
            o = 3 + 3 * k
            x, y, z = params[b, o], params[b, o + 1], params[b, o + 2]
            th = math.sqrt(x * x + y * y + z * z)
            if th < 1e-8:
                sa = 1.0 - th * th / 6.0
                cb = 0.5 - th * th / 24.0
            else:
                sa = math.sin(th) / th
                cb = (1.0 - math.cos(th)) / (th * th)
            # R = I + sa K + cb K^2, K the cross-product matrix of (x, y, z)
            xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
            R = rot[b, bone]
            R[0, 0] = 1.0 - cb * (yy + zz)
            R[1, 1] = 1.0 - cb * (xx + zz)
            R[2, 2] = 1.0 - cb * (xx + yy)
            R[0, 1] = -sa * z + cb * xy
            R[1, 0] = sa * z + cb * xy
            R[0, 2] = sa * y + cb * xz
            R[2, 0] = -sa * y + cb * xz
            R[1, 2] = -sa * x + cb * yz
            R[2, 1] = sa * x + cb * yz
        G[b, 0] = rot[b, 0]
        for a in range(3):
            stack[b, 0, a] = params[b, a]
        for i in range(1, nb):
            p = parents[i]
            Gp = G[b, p]
            Ri = rot[b, i]
            for r in range(3):
                for c in range(3):
                    G[b, i, r, c] = Gp[r, 0] * Ri[0, c] + Gp[r, 1] * Ri[1, c] + Gp[r, 2] * Ri[2, c]
            d0 = rest_heads[i, 0] - rest_heads[p, 0]
            d1 = rest_heads[i, 1] - rest_heads[p, 1]
            d2 = rest_heads[i, 2] - rest_heads[p, 2]
            for r in range(3):
                stack[b, i, r] = stack[b, p, r] + Gp[r, 0] * d0 + Gp[r, 1] * d1 + Gp[r, 2] * d2
        for i in range(nb):
            Gi = G[b, i]
            for r in range(3):
                stack[b, nb + i, r] = (stack[b, i, r] + Gi[r, 0] * offsets[i, 0] + Gi[r, 1] * offsets[i, 1]
                                       + Gi[r, 2] * offsets[i, 2])
    return G, stack, rot


@njit(cache=True)
def mean_shift_modes(x, w, h, floor, start, n_iter, tol):
    """Weighted Laplacian-kernel mean-shift of ``models.meanshift.mean_shift``, one part at a time.

    x (N, 3); w (P, N) weights; h, floor (P,); start (P, 3). Each part iterates until its step is below
    ``tol`` or ``n_iter`` steps, as the numpy version; voxels of weight exactly 0 (most of a forest's
    probabilities) are skipped, which changes nothing. Returns (centres (P, 3), confidence (P,)).
    """
    P, N = w.shape
    out = start.copy()
    conf = np.zeros(P)
    for p in range(P):
        cx, cy, cz = out[p, 0], out[p, 1], out[p, 2]
        inv_h = 1.0 / h[p]
        fl = floor[p]
        nz = np.flatnonzero(w[p])
        for _ in range(n_iter):
            s = sx = sy = sz = 0.0
            for j in nz:
                dx, dy, dz = x[j, 0] - cx, x[j, 1] - cy, x[j, 2] - cz
                d = math.sqrt(dx * dx + dy * dy + dz * dz)
                g = w[p, j] * math.exp(-d * inv_h) / max(d, fl)
                s += g
                sx += g * x[j, 0]
                sy += g * x[j, 1]
                sz += g * x[j, 2]
            if not s > 1e-300:
                break
            nx, ny, nz_ = sx / s, sy / s, sz / s
            step = math.sqrt((nx - cx) ** 2 + (ny - cy) ** 2 + (nz_ - cz) ** 2)
            cx, cy, cz = nx, ny, nz_
            if step < tol:
                break
        out[p, 0], out[p, 1], out[p, 2] = cx, cy, cz
        f = 0.0
        for j in nz:
            dx, dy, dz = x[j, 0] - cx, x[j, 1] - cy, x[j, 2] - cz
            f += w[p, j] * math.exp(-math.sqrt(dx * dx + dy * dy + dz * dz) * inv_h)
        conf[p] = f / N
    return out, conf
