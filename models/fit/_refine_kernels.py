"""Compiled silhouette residuals of the refinement stage (``models.fit.refine``), for a batch of poses.

One call evaluates every parameter vector of a forward-difference Jacobian at once, so the solver pays
one Python round trip per Jacobian, not one per column.
"""

from __future__ import annotations

import math

import numpy as np

from models._jit import njit


@njit(cache=True, inline="always")
def _project(K, R, t, dist, x, y, z):
    """``models.hull.camera.Camera.project`` of one world point: (u, v, depth)."""
    cx = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + t[0]
    cy = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + t[1]
    cz = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + t[2]
    if cz < 1e-6:
        cz = 1e-6
    a, b = cx / cz, cy / cz
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    if k1 != 0.0 or k2 != 0.0 or p1 != 0.0 or p2 != 0.0 or k3 != 0.0:
        r2 = a * a + b * b
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        ad = a * radial + 2.0 * p1 * a * b + p2 * (r2 + 2.0 * a * a)
        bd = b * radial + p1 * (r2 + 2.0 * b * b) + 2.0 * p2 * a * b
        a, b = ad, bd
    return K[0, 0] * a + K[0, 1] * b + K[0, 2], K[1, 1] * b + K[1, 2], cz


@njit(cache=True, inline="always")
def _sample(sd, w, h, u, v, step):
    """Bilinear sample of a signed distance image (image pixels, > 0 inside the mask) at grid point (u, v);
    beyond the grid the border value minus the distance beyond it (``step`` image pixels per grid pixel):
    outside stays outside, with a gradient."""
    uc = min(max(u, 0.0), w - 1.0)
    vc = min(max(v, 0.0), h - 1.0)
    beyond = math.sqrt((u - uc) ** 2 + (v - vc) ** 2)
    i0 = min(int(vc), h - 2) if h > 1 else 0
    j0 = min(int(uc), w - 2) if w > 1 else 0
    fy = vc - i0
    fx = uc - j0
    i1 = min(i0 + 1, h - 1)
    j1 = min(j0 + 1, w - 1)
    val = ((1 - fy) * ((1 - fx) * sd[i0, j0] + fx * sd[i0, j1]) + fy * ((1 - fx) * sd[i1, j0] + fx * sd[i1, j1]))
    return val - step * beyond


@njit(cache=True)
def silhouette_residuals(stack, cap_refs, cap_s, cap_r, t_samples, Ks, Rs, ts, dists, sd, offsets, steps, sizes,
                         image, pix, n_pix, kappa, w_in, w_cov, tol, assign_rest):
    """Residuals (B, C T V + V M), metres, of the capsule body posed by ``stack`` (B, 62, 3) [heads; tails].

    Capsule c runs from a = stack[i_a] + s_a (stack[j_a] - stack[i_a]) to b likewise (cap_refs (C, 4) =
    i_a, j_a, i_b, j_b; cap_s (C, 2) = s_a, s_b), radius cap_r (C, 2) metres at a and b.
    Inside: at T points along each axis (t_samples) and in each of V views, w_in max(0, kappa r_px - sd),
    sd the view's signed distance to the mask boundary in image pixels (sd (V, H, W) over the view's crop,
    every steps[v]-th pixel: image pixel (u, v) is sd[v, (v - offsets[v, 1]) / steps[v], (u - offsets[v, 0]) /
    steps[v]], sizes (V, 2) = crop width, height; points beyond image (V, 2) = width, height: 0), r_px the
    projected radius; times depth / fx, so a pixel counts as the metres it spans there.
    Coverage: per view the first n_pix[v] of pix (V, M, 2) (u, v) mask pixels, w_cov max(0, distance to the
    nearest projected capsule outline - tol), pixels -> metres at the capsule's depth (unused slots: 0).
    assign_rest: rows 1.. of the batch measure each pixel against the capsule nearest it in row 0 only
    (the active piece of the min: a forward-difference Jacobian of the min, C times cheaper, the same
    away from ties).

    A capsule whose four reference joints are bitwise those of row 0 (a Jacobian column moves one bone's
    subtree) takes row 0's projection and residuals instead of computing them again: the same numbers,
    about 3x cheaper for a Jacobian.
    """
    B = stack.shape[0]
    C = cap_refs.shape[0]
    T = t_samples.shape[0]
    V = Ks.shape[0]
    M = pix.shape[1]
    out = np.zeros((B, C * T * V + V * M))
    pu = np.empty((C, 2))
    pv = np.empty((C, 2))
    pr = np.empty((C, 2))
    pz = np.empty(C)
    assign = np.zeros((V, M), dtype=np.int64)
    pu0 = np.empty((V, C, 2))
    pv0 = np.empty((V, C, 2))
    pr0 = np.empty((V, C, 2))
    pz0 = np.empty((V, C))
    same = np.zeros(C, dtype=np.bool_)
    for b in range(B):
        for c in range(C):
            same[c] = False
            if b > 0:
                same[c] = True
                for q in range(4):
                    i = cap_refs[c, q]
                    if stack[b, i, 0] != stack[0, i, 0] or stack[b, i, 1] != stack[0, i, 1] \
                            or stack[b, i, 2] != stack[0, i, 2]:
                        same[c] = False
        for v in range(V):
            K, R, t, dist = Ks[v], Rs[v], ts[v], dists[v]
            w, h = sizes[v, 0], sizes[v, 1]
            fx = K[0, 0]
            for c in range(C):
                if same[c]:
                    for e in range(2):
                        pu[c, e], pv[c, e], pr[c, e] = pu0[v, c, e], pv0[v, c, e], pr0[v, c, e]
                    pz[c] = pz0[v, c]
                    for k in range(T):
                        out[b, (c * T + k) * V + v] = out[0, (c * T + k) * V + v]
                    continue
                ia, ja, ib, jb = cap_refs[c, 0], cap_refs[c, 1], cap_refs[c, 2], cap_refs[c, 3]
                sa, sb = cap_s[c, 0], cap_s[c, 1]
                for e in range(2):
                    i, j, s = (ia, ja, sa) if e == 0 else (ib, jb, sb)
                    x = stack[b, i, 0] + s * (stack[b, j, 0] - stack[b, i, 0])
                    y = stack[b, i, 1] + s * (stack[b, j, 1] - stack[b, i, 1])
                    z = stack[b, i, 2] + s * (stack[b, j, 2] - stack[b, i, 2])
                    u, vv, d = _project(K, R, t, dist, x, y, z)
                    pu[c, e], pv[c, e], pr[c, e] = u, vv, fx * cap_r[c, e] / d
                    if e == 0:
                        pz[c] = d
                    else:
                        pz[c] = 0.5 * (pz[c] + d)
                # inside: points along the axis (projected linearly between the projected ends)
                for k in range(T):
                    tk = t_samples[k]
                    u = pu[c, 0] + tk * (pu[c, 1] - pu[c, 0])
                    vv = pv[c, 0] + tk * (pv[c, 1] - pv[c, 0])
                    r = pr[c, 0] + tk * (pr[c, 1] - pr[c, 0])
                    if u < -0.5 or vv < -0.5 or u > image[v, 0] - 0.5 or vv > image[v, 1] - 0.5:
                        continue          # beyond the image: the mask cannot say (residual 0)
                    s_in = _sample(sd[v], w, h, (u - offsets[v, 0]) / steps[v], (vv - offsets[v, 1]) / steps[v],
                                   steps[v])
                    out[b, (c * T + k) * V + v] = w_in * max(0.0, kappa * r - s_in) * pz[c] / fx
                if b == 0:
                    for e in range(2):
                        pu0[v, c, e], pv0[v, c, e], pr0[v, c, e] = pu[c, e], pv[c, e], pr[c, e]
                    pz0[v, c] = pz[c]
            # coverage: each mask pixel to the nearest projected capsule
            o = C * T * V + v * M
            for m in range(n_pix[v]):
                qu, qv = pix[v, m, 0], pix[v, m, 1]
                best = 1e30
                zb = pz[0]
                c0, c1 = 0, C
                if assign_rest and b > 0:
                    c0 = assign[v, m]
                    c1 = c0 + 1
                    if same[c0]:
                        out[b, o + m] = out[0, o + m]
                        continue
                for c in range(c0, c1):
                    du, dv = pu[c, 1] - pu[c, 0], pv[c, 1] - pv[c, 0]
                    L2 = du * du + dv * dv + 1e-12
                    tt = ((qu - pu[c, 0]) * du + (qv - pv[c, 0]) * dv) / L2
                    tt = min(max(tt, 0.0), 1.0)
                    eu, ev = qu - pu[c, 0] - tt * du, qv - pv[c, 0] - tt * dv
                    dd = math.sqrt(eu * eu + ev * ev) - (pr[c, 0] + tt * (pr[c, 1] - pr[c, 0]))
                    if dd < best:
                        best, zb = dd, pz[c]
                        if b == 0:
                            assign[v, m] = c
                out[b, o + m] = w_cov * max(0.0, best * zb / fx - tol)
    return out


@njit(cache=True)
def render_capsules(stack, cap_refs, cap_s, cap_r, K, R, t, dist, width, height):
    """(height, width) bool: the capsule body posed by ``stack`` (62, 3) projected into one view (each
    capsule as the 2D capsule of its projected axis and radii), for coverage / IoU figures."""
    C = cap_refs.shape[0]
    out = np.zeros((height, width), dtype=np.bool_)
    for c in range(C):
        ends = np.empty((2, 3))
        for e in range(2):
            i, j = cap_refs[c, 2 * e], cap_refs[c, 2 * e + 1]
            s = cap_s[c, e]
            x = stack[i, 0] + s * (stack[j, 0] - stack[i, 0])
            y = stack[i, 1] + s * (stack[j, 1] - stack[i, 1])
            z = stack[i, 2] + s * (stack[j, 2] - stack[i, 2])
            u, v, d = _project(K, R, t, dist, x, y, z)
            ends[e, 0], ends[e, 1], ends[e, 2] = u, v, K[0, 0] * cap_r[c, e] / d
        du, dv = ends[1, 0] - ends[0, 0], ends[1, 1] - ends[0, 1]
        L2 = du * du + dv * dv + 1e-12
        rmax = max(ends[0, 2], ends[1, 2])
        u0 = max(int(min(ends[0, 0], ends[1, 0]) - rmax) - 1, 0)
        u1 = min(int(max(ends[0, 0], ends[1, 0]) + rmax) + 2, width)
        v0 = max(int(min(ends[0, 1], ends[1, 1]) - rmax) - 1, 0)
        v1 = min(int(max(ends[0, 1], ends[1, 1]) + rmax) + 2, height)
        for row in range(v0, v1):
            for col in range(u0, u1):
                tt = ((col - ends[0, 0]) * du + (row - ends[0, 1]) * dv) / L2
                tt = min(max(tt, 0.0), 1.0)
                eu, ev = col - ends[0, 0] - tt * du, row - ends[0, 1] - tt * dv
                if eu * eu + ev * ev <= (ends[0, 2] + tt * (ends[1, 2] - ends[0, 2])) ** 2:
                    out[row, col] = True
    return out


@njit(cache=True)
def _edt_sq_rows(f, out):
    """Per row of ``f`` (squared distances along columns; -1: none), the exact squared Euclidean distance to
    the nearest background pixel: Felzenszwalb & Huttenlocher's lower envelope of parabolas, over the
    row's pixels that have a finite value (all arithmetic on integers held exactly in float64)."""
    H, W = f.shape
    v = np.empty(W, dtype=np.int64)
    z = np.empty(W + 1)
    for i in range(H):
        k = -1
        for q in range(W):
            fq = f[i, q]
            if fq < 0:
                continue
            if k < 0:
                k = 0
                v[0] = q
                z[0] = -1e300
                z[1] = 1e300
                continue
            p = v[k]
            s = ((fq + q * q) - (f[i, p] + p * p)) / (2.0 * (q - p))
            while s <= z[k]:            # z[0] = -1e300: stops at the first site
                k -= 1
                p = v[k]
                s = ((fq + q * q) - (f[i, p] + p * p)) / (2.0 * (q - p))
            k += 1
            v[k] = q
            z[k] = s
            z[k + 1] = 1e300
        if k < 0:
            for q in range(W):
                out[i, q] = -1.0
            continue
        j = 0
        for q in range(W):
            while z[j + 1] < q:
                j += 1
            p = v[j]
            out[i, q] = (q - p) * (q - p) + f[i, p]


@njit(cache=True)
def signed_distance(mask):
    """(H, W) float64: distance from each mask pixel to the nearest background pixel minus the distance
    from each background pixel to the nearest mask pixel, in pixels: ``scipy.ndimage.distance_transform_edt``
    of the mask less that of its complement, to the bit (both are square roots of the same exact integer
    squared distances). Here because scipy.ndimage's import costs a one-frame call ~0.17 s CPU."""
    H, W = mask.shape
    res = np.zeros((H, W))
    col = np.empty((H, W))
    sq = np.empty((H, W))
    for inside in (True, False):
        # along columns: squared distance to the nearest pixel of the other kind (-1: none in the column)
        for c in range(W):
            last = -1
            for r in range(H):
                if mask[r, c] != inside:
                    last = r
                col[r, c] = -1.0 if last < 0 else float((r - last) * (r - last))
            last = -1
            for r in range(H - 1, -1, -1):
                if mask[r, c] != inside:
                    last = r
                if last >= 0:
                    d = float((last - r) * (last - r))
                    if col[r, c] < 0 or d < col[r, c]:
                        col[r, c] = d
        _edt_sq_rows(col, sq)
        for r in range(H):
            for c in range(W):
                if mask[r, c] == inside and sq[r, c] > 0:
                    d = np.sqrt(sq[r, c])
                    res[r, c] += d if inside else -d
    return res
