"""Compiled distance outside a hull (``models.hull.distance.HullDistance``): bucketed occupied cells and
the distance of one point to the nearest, called inside the skeleton fit's compiled residuals.

Why not scipy's KD-tree: numba cannot call it from inside the fit's compiled solver.
"""

from __future__ import annotations

import math

import numpy as np

from models._jit import njit


@njit(cache=True)
def hull_lookup(ijk, origin, size, tol, bucket_cells, margin):
    """``models.hull.distance.HullDistance.lookup``'s arrays from the hull's cells (N, 3): the occupancy of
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
    """``models.hull.distance.HullDistance`` of one point from its ``lookup()`` arrays: 0 when the point's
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
