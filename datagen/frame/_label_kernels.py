"""Compiled nearest-vertex search of ``datagen.frame.labels``: a k-d tree over the posed mesh vertices
queried in the hull's lattice order, each query starting from the previous voxel's nearest vertex.

Neighbouring voxels have nearby nearest vertices, so that start bounds the answer to within a voxel
diagonal and the search opens ~3 leaves per voxel; scipy's ``cKDTree`` starts every query from an
infinite bound. Node boxes are the boxes of their points, which hug the body surface, so a voxel deep in
the hull is not near every cell that spans the body's inside. The answer is the exact nearest vertex by
squared distance (x-v)^2 + (y-v)^2 + (z-v)^2: only an exact tie between two vertices could pick another
one than scipy (none in the 1.0 M voxels of the benchmark's first 44 frames); ``label_voxels(...,
reference=True)`` runs scipy's tree for the comparison.
"""

from __future__ import annotations

import numpy as np

from models._jit import njit

#: points per leaf: 32 measured fastest for the 13k body vertices against ~20k hull voxels (8: +30 %)
LEAF_SIZE = 32


@njit(cache=True)
def _select(data, perm, a, b, m, d):
    """Reorder rows a:b of data (and perm with them) so that row m holds the point of rank m - a along
    axis d, no row before it above it and none after it below it (Hoare quickselect)."""
    lo, hi = a, b - 1
    while hi > lo:
        pivot = data[(lo + hi) // 2, d]
        i, j = lo, hi
        while i <= j:
            while data[i, d] < pivot:
                i += 1
            while data[j, d] > pivot:
                j -= 1
            if i <= j:
                for k in range(3):
                    data[i, k], data[j, k] = data[j, k], data[i, k]
                perm[i], perm[j] = perm[j], perm[i]
                i += 1
                j -= 1
        if m <= j:
            hi = j
        elif m >= i:
            lo = i
        else:
            break


@njit(cache=True)
def build(pts, leaf_size):
    """k-d tree of pts (V, 3): (points in tree order (V, 3), their rows in pts (V,), per node: first and
    end point, bounding box of its points (nodes, 2, 3), children (-1: a leaf)). Median split on the
    widest axis of the node's box."""
    n = pts.shape[0]
    data = pts.copy()
    perm = np.arange(n)
    cap = 2 * (n // max(leaf_size // 2, 1) + 1) + 1
    lo = np.zeros(cap, dtype=np.int64)
    hi = np.zeros(cap, dtype=np.int64)
    box = np.zeros((cap, 2, 3))
    child = np.full((cap, 2), -1, dtype=np.int64)
    lo[0], hi[0] = 0, n
    count = 1
    stack = np.empty(128, dtype=np.int64)
    stack[0] = 0
    sp = 1
    while sp:
        sp -= 1
        nd = stack[sp]
        a, b = lo[nd], hi[nd]
        mn0, mn1, mn2 = np.inf, np.inf, np.inf
        mx0, mx1, mx2 = -np.inf, -np.inf, -np.inf
        for r in range(a, b):
            mn0, mx0 = min(mn0, data[r, 0]), max(mx0, data[r, 0])
            mn1, mx1 = min(mn1, data[r, 1]), max(mx1, data[r, 1])
            mn2, mx2 = min(mn2, data[r, 2]), max(mx2, data[r, 2])
        box[nd, 0, 0], box[nd, 0, 1], box[nd, 0, 2] = mn0, mn1, mn2
        box[nd, 1, 0], box[nd, 1, 1], box[nd, 1, 2] = mx0, mx1, mx2
        w0, w1, w2 = mx0 - mn0, mx1 - mn1, mx2 - mn2
        d = 0 if w0 >= w1 and w0 >= w2 else (1 if w1 >= w2 else 2)
        if b - a <= leaf_size or max(w0, w1, w2) <= 0.0:
            continue  # a leaf (all points equal: a leaf however many)
        m = (a + b) // 2
        _select(data, perm, a, b, m, d)
        left, right = count, count + 1
        count += 2
        lo[left], hi[left], lo[right], hi[right] = a, m, m, b
        child[nd, 0], child[nd, 1] = left, right
        stack[sp], stack[sp + 1] = left, right
        sp += 2
    return data, perm, lo[:count], hi[:count], box[:count], child[:count]


@njit(cache=True, inline="always")
def _box_d2(box, nd, x0, x1, x2):
    """Squared distance from (x0, x1, x2) to node nd's box (0 inside)."""
    e0 = max(box[nd, 0, 0] - x0, 0.0, x0 - box[nd, 1, 0])
    e1 = max(box[nd, 0, 1] - x1, 0.0, x1 - box[nd, 1, 1])
    e2 = max(box[nd, 0, 2] - x2, 0.0, x2 - box[nd, 1, 2])
    return e0 * e0 + e1 * e1 + e2 * e2


@njit(cache=True)
def nearest(q, data, perm, lo, hi, box, child):
    """For each query q (N, 3): (row of its nearest point in the tree's pts (N,), squared distance (N,)).

    Depth first, the nearer child first; a node is skipped when its box is not closer than the best point
    so far, with a 1e-9 relative margin so rounding in the box distance never skips the nearest point."""
    N = q.shape[0]
    out = np.empty(N, dtype=np.int64)
    out_d2 = np.empty(N)
    st_node = np.empty(128, dtype=np.int64)
    st_rd = np.empty(128)
    best = -1
    for i in range(N):
        x0, x1, x2 = q[i, 0], q[i, 1], q[i, 2]
        d2 = np.inf
        if best >= 0:  # the previous query's nearest point: an upper bound close to the answer
            e0, e1, e2 = x0 - data[best, 0], x1 - data[best, 1], x2 - data[best, 2]
            d2 = e0 * e0 + e1 * e1 + e2 * e2
        st_node[0], st_rd[0] = 0, 0.0
        sp = 1
        while sp:
            sp -= 1
            if st_rd[sp] > d2 * (1.0 + 1e-9):
                continue
            nd = st_node[sp]
            while child[nd, 0] >= 0:
                a, b = child[nd, 0], child[nd, 1]
                da, db = _box_d2(box, a, x0, x1, x2), _box_d2(box, b, x0, x1, x2)
                if db < da:
                    a, b, da, db = b, a, db, da
                if db <= d2 * (1.0 + 1e-9):
                    st_node[sp], st_rd[sp] = b, db
                    sp += 1
                if da > d2 * (1.0 + 1e-9):
                    nd = -1
                    break
                nd = a
            if nd < 0:
                continue
            for r in range(lo[nd], hi[nd]):
                e0, e1, e2 = x0 - data[r, 0], x1 - data[r, 1], x2 - data[r, 2]
                d = e0 * e0 + e1 * e1 + e2 * e2
                if d < d2:
                    d2, best = d, r
        out[i], out_d2[i] = perm[best], d2
    return out, out_d2
