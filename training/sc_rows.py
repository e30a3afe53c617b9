"""Chosen rows of a frame's 3D shape context, identical to the rows of the full computation.

Why: a version-2 shard stores voxels and sample indices, not shape contexts, and training keeps only
``voxels_per_frame`` (300) of each frame's 2000 samples. Each row is the histogram of one sample against
all the others, so only the kept rows need their pairs binned: ~15 % of the work. Two things are still
global to the frame and are computed exactly as ``models.descriptors.shape_context`` computes them:

* the radial scale, the mean of all n^2 pair distances, summed in float64 chunk by chunk over the same
  ``chunk_pairs // n``-row chunks (the sum's rounding depends on the chunking); it needs only the
  distances, no angle;
* the reference's flat histogram lets an index of -1 (azimuth bin -1 at elevation and radial bin 0)
  of row i+1 land in the last bin of row i; so row i+1 is checked for azimuths within rounding of -pi
  and, should one fall below bin 0, that row's pairs are binned and the spill added.

The binning repeats ``models.descriptors._shape_context_reference``'s float32 operations on the chosen
rows (the definition of the result); ``tests/test_reader.py`` checks equality with ``shape_context``.
"""

from __future__ import annotations

import numpy as np

from models.descriptors import DEFAULT_CONFIG, DescriptorConfig, yaw_matrix

__all__ = ["shape_context_rows", "frame_rows"]


def _body_frame(points, origin, yaw):
    q = ((np.asarray(points, np.float64) - np.asarray(origin, np.float64)) @ yaw_matrix(float(yaw))
         ).astype(np.float32)
    return tuple(np.ascontiguousarray(q[:, k]) for k in range(3))


def _scale(X, Y, Z, chunk_pairs: int) -> float:
    """Mean pairwise distance, summed exactly as ``descriptors._shape_context_reference`` sums it."""
    n = len(X)
    rows = max(1, chunk_pairs // n)
    rsum = 0.0
    for a in range(0, n, rows):
        b = min(a + rows, n)
        dx = X[None, :] - X[a:b, None]
        dy = Y[None, :] - Y[a:b, None]
        dz = Z[None, :] - Z[a:b, None]
        h2 = dx * dx
        h2 += dy * dy
        dz *= dz
        h2 += dz
        rsum += float(np.sqrt(h2).sum(dtype=np.float64))
    return rsum / (n * (n - 1))


def _azimuth_bins(X, Y, rows, c: DescriptorConfig):
    dx = X[None, :] - X[rows, None]
    dy = Y[None, :] - Y[rows, None]
    az = np.arctan2(dy, dx)
    az += np.float32(np.pi)
    az *= np.float32(c.sc_azimuth / (2 * np.pi))
    np.floor(az, out=az)
    np.minimum(az, c.sc_azimuth - 1, out=az)
    return dx, dy, az


def _below_first_azimuth_bin(X, Y, rows, c: DescriptorConfig) -> np.ndarray:
    """(len(rows),) bool: does any pair of the row fall in azimuth bin -1? Only an azimuth within
    float32 rounding of -pi can (dy <= 0 and |dy| << -dx); arctan2 runs on those pairs only, so the
    check costs two subtractions per pair instead of a row's binning."""
    dx = X[None, :] - X[rows, None]
    dy = Y[None, :] - Y[rows, None]
    near = (dx < 0) & (dy <= 0) & (dy > -1e-3 * -dx) | ~np.isfinite(dx) | ~np.isfinite(dy)
    out = np.zeros(len(rows), dtype=bool)
    for i in np.flatnonzero(near.any(axis=1)):
        az = np.arctan2(dy[i], dx[i])  # the whole row, contiguous, as the full computation calls it
        az += np.float32(np.pi)
        az *= np.float32(c.sc_azimuth / (2 * np.pi))
        out[i] = bool((np.floor(az) < 0).any())
    return out


def _local_bins(X, Y, Z, rows, c: DescriptorConfig, log_c, inv_dlog) -> np.ndarray:
    """(len(rows), n) int32 bin r*EA + e*A + a of every pair (row, j), in [-1, D); the reference's ops."""
    dx, dy, az = _azimuth_bins(X, Y, rows, c)
    dz = Z[None, :] - Z[rows, None]
    h2 = dx * dx
    h2 += dy * dy
    np.sqrt(h2, out=dx)
    el = np.arctan2(dz, dx)
    dz *= dz
    h2 += dz
    np.sqrt(h2, out=dy)
    with np.errstate(divide="ignore"):
        logr = np.log(dy)
    el += np.float32(np.pi / 2)
    el *= np.float32(c.sc_elevation / np.pi)
    np.floor(el, out=el)
    np.minimum(el, c.sc_elevation - 1, out=el)
    el *= c.sc_azimuth
    el += az
    logr -= log_c
    logr *= inv_dlog
    np.floor(logr, out=logr)
    np.clip(logr, 0, c.sc_radial - 1, out=logr)
    logr *= c.sc_elevation * c.sc_azimuth
    el += logr
    return el.astype(np.int32)


def shape_context_rows(X, Y, Z, rows, config: DescriptorConfig = DEFAULT_CONFIG,
                       chunk_pairs: int = 1 << 18, block: int = 64) -> np.ndarray:
    """(len(rows), sc_dim) float32: rows ``rows`` of the shape context of body-frame samples X, Y, Z (n,)."""
    c = config
    n, D = len(X), c.sc_dim
    rows = np.asarray(rows, dtype=np.int64)
    scale = _scale(X, Y, Z, chunk_pairs)
    if scale <= 0:
        raise ValueError("shape_context: all sampled points coincide (mean pairwise distance is 0)")
    log_c = np.float32(np.log(scale * c.r_min))
    inv_dlog = np.float32(c.sc_radial / np.log(c.r_max / c.r_min))
    out = np.empty((len(rows), D), dtype=np.float32)
    for s in range(0, len(rows), block):
        r = rows[s:s + block]
        k = _local_bins(X, Y, Z, r, c, log_c, inv_dlog)
        k[np.arange(len(r)), r] = D  # the self-pair: dropped
        k[k < 0] = D                 # spills into the previous row: handled below
        flat = (np.arange(len(r), dtype=np.int64)[:, None] * (D + 1) + k).ravel()
        counts = np.bincount(flat, minlength=len(r) * (D + 1)).reshape(len(r), D + 1)[:, :D]
        nxt = r + 1
        nxt_ok = nxt < n
        if nxt_ok.any():  # the reference's spill of row i+1's index -1 into row i's last bin
            maybe = _below_first_azimuth_bin(X, Y, nxt[nxt_ok], c)
            if maybe.any():
                cand = nxt[nxt_ok][maybe]
                kn = _local_bins(X, Y, Z, cand, c, log_c, inv_dlog)
                kn[np.arange(len(cand)), cand] = D
                spill = (kn == -1).sum(axis=1)
                counts[np.flatnonzero(nxt_ok)[maybe], D - 1] += spill
        out[s:s + block] = counts
    out /= np.float32(n - 1)
    return out


def frame_rows(args) -> np.ndarray:
    """Picklable job: ``(sampled points (n, 3) metres, rows, root (3,), yaw, config)`` -> float16 rows,
    as the dataset's ``shape_context(...).astype(float16)`` gives them."""
    points, rows, root, yaw, cfg = args
    X, Y, Z = _body_frame(points, root, yaw)
    return shape_context_rows(X, Y, Z, rows, cfg).astype(np.float16)
