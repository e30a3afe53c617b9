"""Compiled inner loops of the octree carve (``models.hull.carve``): integral images, the cube
footprint tests per level, sorted cells and centre-in-mask lookups. The numpy reference beside them is
``carve(..., reference=True)``; the tests compare the two.
"""

from __future__ import annotations

import numpy as np

from models._jit import njit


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

    A cube leaves the views' loop as soon as one view finds its footprint empty (carved). Cubes come in
    runs of neighbours (a parent's 8 children are consecutive), so the loop starts at the view that carved
    the last carved cube; the answer does not depend on the order the views are tried in. Per view: the 8
    corners in camera space, footprint = pixel bounding box of their projections widened to every pixel
    touched, silhouette pixel count from the view's summed-area table (``tables[c]``, (H+1, W+1))."""
    M = lo_w.shape[0]
    C = Rs.shape[0]
    undecided = np.ones(M, dtype=np.bool_)
    full_all = np.ones(M, dtype=np.bool_)
    first = 0
    for m in range(M):
        for cc in range(C):
            c = first + cc
            if c >= C:
                c -= C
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
                first = c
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
