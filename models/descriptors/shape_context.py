"""Hull descriptors: the cylindrical descriptor (orientation input) and the 3D shape context (per voxel).

Both are used at data time and at inference time, so their settings travel inside trained models as a
`DescriptorConfig`. Points are (N, 3) world coordinates in metres (e.g. `VoxelGrid.centres()`).
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, fields

import numpy as np

from models.body.rotations import yaw_matrix

__all__ = ["DescriptorConfig", "cylindrical_descriptor", "sample_voxels", "shape_context", "yaw_matrix"]


@dataclass(frozen=True)
class DescriptorConfig:
    """Bin layout of both descriptors.

    Cylindrical: ``cyl_axial x cyl_radial x cyl_angular`` bins (400 by default), flattened in that
    order (axial slowest). Shape context: ``sc_radial x sc_elevation x sc_azimuth`` (1600), flattened
    the same way, radii log-spaced from ``r_min`` to ``r_max`` in units of the mean pairwise distance of
    the sampled voxels; ``n_samples`` voxels per frame.
    """

    cyl_axial: int = 10
    cyl_radial: int = 5
    cyl_angular: int = 8
    sc_radial: int = 10
    sc_elevation: int = 10
    sc_azimuth: int = 16
    r_min: float = 1.0 / 16.0
    r_max: float = 4.0
    n_samples: int = 2000

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type in ("int", int):
                if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                    raise ValueError(f"DescriptorConfig: field {f.name!r} must be a positive integer, "
                                     f"got {v!r}")
            elif not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"DescriptorConfig: field {f.name!r} must be a positive number, got {v!r}")
        if self.r_max <= self.r_min:
            raise ValueError(f"DescriptorConfig: r_max ({self.r_max}) must exceed r_min ({self.r_min})")
        if self.sc_dim * max(self.n_samples, 1) >= 1 << 24:
            raise ValueError("DescriptorConfig: sc bins x n_samples must stay below 2**24 "
                             "(float32-exact index)")

    @property
    def cyl_dim(self) -> int:
        return self.cyl_axial * self.cyl_radial * self.cyl_angular

    @property
    def sc_dim(self) -> int:
        return self.sc_radial * self.sc_elevation * self.sc_azimuth

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> DescriptorConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"DescriptorConfig: unknown field(s) {sorted(unknown)}")
        return cls(**d)


DEFAULT_CONFIG = DescriptorConfig()


def _points(points, what: str) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"{what}: points must have shape (N, 3), got {pts.shape}")
    if len(pts) == 0:
        raise ValueError(f"{what}: need at least one point, got an empty hull")
    if not np.all(np.isfinite(pts)):
        raise ValueError(f"{what}: points contain NaN or inf")
    return pts


def _bin(x: np.ndarray, lo: float, width: float, n: int) -> np.ndarray:
    """Uniform bins of ``width`` from ``lo``; values at or past the last edge go to bin n-1."""
    if width <= 0:
        return np.zeros(x.shape, dtype=np.int64)
    return np.clip(np.floor((x - lo) / width), 0, n - 1).astype(np.int64)


def cylindrical_descriptor(points, config: DescriptorConfig = DEFAULT_CONFIG) -> np.ndarray:
    """(N, 3) hull points, metres -> (cyl_dim,) float64 normalised counts (sum 1).

    Vertical (world Z) axis through the hull's x-y centroid; axial bins span the hull's z range, radial
    bins [0, max distance from the axis], angular bins atan2(dy, dx) over [-pi, pi) in the WORLD frame,
    so the descriptor changes when the person turns: that is what lets it regress orientation.
    """
    pts = _points(points, "cylindrical_descriptor")
    c = config
    d = pts[:, :2] - pts[:, :2].mean(axis=0)
    z = pts[:, 2]
    rho = np.hypot(d[:, 0], d[:, 1])
    zmin, height, radius = z.min(), np.ptp(z), rho.max()
    a = _bin(z, zmin, height / c.cyl_axial, c.cyl_axial)
    r = _bin(rho, 0.0, radius / c.cyl_radial, c.cyl_radial)
    t = _bin(np.arctan2(d[:, 1], d[:, 0]), -np.pi, 2 * np.pi / c.cyl_angular, c.cyl_angular)
    idx = (a * c.cyl_radial + r) * c.cyl_angular + t
    hist = np.bincount(idx, minlength=c.cyl_dim).astype(np.float64)
    return hist / hist.sum()


def sample_voxels(n_points: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n,) int64 indices into n_points, uniform without replacement.

    If the hull has fewer than n points, every point is taken once and the remainder is drawn with
    replacement, so the output shape is fixed (datasets store n rows per frame).
    """
    if n_points < 1:
        raise ValueError("sample_voxels: the hull is empty (n_points = 0)")
    if n < 1:
        raise ValueError(f"sample_voxels: n must be >= 1, got {n}")
    if n_points >= n:
        return np.sort(rng.choice(n_points, size=n, replace=False))
    extra = rng.choice(n_points, size=n - n_points, replace=True)
    return np.sort(np.concatenate([np.arange(n_points), extra]))


def _orientation(orientation) -> np.ndarray:
    rot = np.asarray(orientation, dtype=np.float64)
    if rot.ndim == 0:
        if not np.isfinite(rot):
            raise ValueError("shape_context: yaw is NaN or inf")
        return yaw_matrix(float(rot))
    if rot.shape != (3, 3) or not np.allclose(rot @ rot.T, np.eye(3), atol=1e-5) or np.linalg.det(rot) < 0:
        raise ValueError("shape_context: orientation must be a yaw in radians or a (3, 3) rotation matrix")
    return rot


def shape_context(points, sample, origin, orientation, n_samples: int | None = None,
                  config: DescriptorConfig = DEFAULT_CONFIG, chunk_pairs: int = 1 << 18,
                  reference: bool = False, rows=None) -> np.ndarray:
    """3D shape context of sampled hull voxels: (n_samples, sc_dim) float32, each row sums to 1.

    points: (N, 3) metres, world. sample: (n,) indices into points, or a Generator (then
    `sample_voxels` draws ``n_samples``, default ``config.n_samples``). origin: (3,) metres, the root
    estimate. orientation: yaw (radians about +Z) or (3, 3) body -> world rotation. rows: only these
    rows (indices into the samples, any order, repeats allowed) of the full result, bit-identical to
    them; each row bins its own pairs only, so training, which keeps ~15 % of a frame's samples, pays
    ~15 % of the frame's pairs (the scale, the mean of all pair distances, is still global).

    Each sampled voxel votes every OTHER sampled voxel (not all N: 2000^2 pairs keep a frame < 100 ms)
    into log-radial x elevation x azimuth bins of the offset expressed in the body frame
    ``q = R^T (p - origin)``, so rotating the hull and the orientation together leaves it unchanged.
    Elevation is atan2(dz, horizontal distance), uniform in angle over [-pi/2, pi/2]; azimuth uniform over
    [-pi, pi). Radii are divided by the mean pairwise distance of the samples (invariant to any rotation,
    and unlike hull height not halved when the person crouches); r < r_min falls in the first radial
    bin, r > r_max in the last, so every other sample votes. Duplicate samples (hulls smaller than n)
    vote at r = 0, i.e. the first radial bin.

    Implementation (``reference=True``, and the definition of the result): float32 per chunk of rows;
    the bin index row*D + (e*A + a) is assembled in float32 (exact below 2**24), the radial part added
    once the scale is known, then one np.bincount. By default a compiled kernel
    (``_kernels.shape_context_counts``) gives the same counts without the float32 transcendental
    functions, handing pairs within rounding distance of a bin edge back to the reference operations;
    without numba, or if the scale's float32 logarithm is not decided by the summation order, the
    reference runs.
    """
    c = config
    pts = _points(points, "shape_context")
    if isinstance(sample, np.random.Generator):
        idx = sample_voxels(len(pts), c.n_samples if n_samples is None else int(n_samples), sample)
    else:
        idx = np.asarray(sample)
        if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer):
            raise ValueError("shape_context: sample must be a 1-D integer index array or a Generator")
        if len(idx) and (idx.min() < 0 or idx.max() >= len(pts)):
            raise ValueError(f"shape_context: sample indices must lie in [0, {len(pts)})")
    n = len(idx)
    if n < 2:
        raise ValueError(f"shape_context: need at least 2 samples, got {n}")
    if n * c.sc_dim >= 1 << 24:
        raise ValueError(f"shape_context: {n} samples x {c.sc_dim} bins exceeds the float32-exact "
                         "index range")
    origin = np.asarray(origin, dtype=np.float64).reshape(-1)
    if origin.shape != (3,) or not np.all(np.isfinite(origin)):
        raise ValueError(f"shape_context: origin must be 3 finite numbers (metres), got {origin}")
    q = ((pts[idx] - origin) @ _orientation(orientation)).astype(np.float32)  # (n, 3) body frame
    X, Y, Z = (np.ascontiguousarray(q[:, k]) for k in range(3))
    want = None
    if rows is not None:
        want = np.asarray(rows)
        if want.ndim != 1 or not np.issubdtype(want.dtype, np.integer) or (
                len(want) and (want.min() < 0 or want.max() >= n)):
            raise ValueError(f"shape_context: rows must be a 1-D integer array of sample rows in [0, {n})")
    if not reference:
        out = _shape_context_fast(X, Y, Z, c, want, chunk_pairs)
        if out is not None:
            return out
    out = _shape_context_reference(X, Y, Z, c, chunk_pairs)
    return out if want is None else out[want]


def _chunks(n: int, chunk_pairs: int):
    """The reference's row chunks (a, b): the float64 sum of the distances depends on them."""
    rows = max(1, chunk_pairs // n)
    return [(a, min(a + rows, n)) for a in range(0, n, rows)]


def _reference_offsets(X, Y, Z, a: int, b: int):
    """float32 (b - a, n) offsets dx, dy, dz of rows a:b to every sample, the horizontal distance h and
    the distance r, by the reference's operations (r = sqrt((dx^2 + dy^2) + dz^2))."""
    dx = X[None, :] - X[a:b, None]
    dy = Y[None, :] - Y[a:b, None]
    dz = Z[None, :] - Z[a:b, None]
    h2 = dx * dx
    h2 += dy * dy
    h = np.sqrt(h2)
    h2 += dz * dz
    return dx, dy, dz, h, np.sqrt(h2, out=h2)


def _reference_scale(X, Y, Z, chunk_pairs: int) -> float:
    """The reference's mean pairwise distance, summed in its order (chunk by chunk, numpy's sum)."""
    n = len(X)
    return sum(float(_reference_offsets(X, Y, Z, a, b)[4].sum(dtype=np.float64))
               for a, b in _chunks(n, chunk_pairs)) / (n * (n - 1))


def _shape_context_reference(X, Y, Z, c: DescriptorConfig, chunk_pairs: int) -> np.ndarray:
    """The numpy float32 pipeline (see `shape_context`) on body-frame float32 coordinates (n,) each."""
    n = len(X)

    D = c.sc_dim
    EA = c.sc_elevation * c.sc_azimuth
    e_scale = np.float32(c.sc_elevation / np.pi)
    a_scale = np.float32(c.sc_azimuth / (2 * np.pi))
    half_pi, pi = np.float32(np.pi / 2), np.float32(np.pi)
    partial = np.empty((n, n), dtype=np.float32)  # row*D + e*A + a
    logr = np.empty((n, n), dtype=np.float32)
    rsum = 0.0
    with np.errstate(divide="ignore"):
        for a, b in _chunks(n, chunk_pairs):
            dx, dy, dz, h, r = _reference_offsets(X, Y, Z, a, b)
            az = np.arctan2(dy, dx)
            el = np.arctan2(dz, h)
            rsum += float(r.sum(dtype=np.float64))
            np.log(r, out=logr[a:b])
            el += half_pi
            el *= e_scale
            np.floor(el, out=el)
            np.minimum(el, c.sc_elevation - 1, out=el)
            az += pi
            az *= a_scale
            np.floor(az, out=az)
            np.minimum(az, c.sc_azimuth - 1, out=az)
            el *= c.sc_azimuth
            el += az
            el += (np.arange(a, b, dtype=np.float32) * D)[:, None]
            partial[a:b] = el
    diag = np.arange(n)
    partial[diag, diag] = n * D  # self-pairs land in a dump row that is dropped below
    scale = rsum / (n * (n - 1))
    if scale <= 0:
        raise ValueError("shape_context: all sampled points coincide (mean pairwise distance is 0)")
    n_r = c.sc_radial
    inv_dlog = np.float32(n_r / np.log(c.r_max / c.r_min))
    logr -= np.float32(np.log(scale * c.r_min))
    logr *= inv_dlog
    np.floor(logr, out=logr)
    np.clip(logr, 0, n_r - 1, out=logr)
    logr *= EA
    partial += logr
    counts = np.bincount(partial.astype(np.int32).ravel(), minlength=(n + 1) * D)[: n * D]
    out = counts.reshape(n, D).astype(np.float32)
    out /= np.float32(n - 1)
    return out


def _reference_elevation_bins(dx, dy, dz, c: DescriptorConfig):
    """float32 elevation bins of offsets (m,) float32 each, by the reference's operations."""
    h2 = dx * dx
    h2 += dy * dy
    el = np.arctan2(dz, np.sqrt(h2))
    el += np.float32(np.pi / 2)
    el *= np.float32(c.sc_elevation / np.pi)
    np.floor(el, out=el)
    return np.minimum(el, c.sc_elevation - 1, out=el)


def _reference_azimuth_bins(dx, dy, c: DescriptorConfig):
    """float32 azimuth bins of offsets (m,) float32 each, by the reference's operations."""
    az = np.arctan2(dy, dx)
    az += np.float32(np.pi)
    az *= np.float32(c.sc_azimuth / (2 * np.pi))
    np.floor(az, out=az)
    return np.minimum(az, c.sc_azimuth - 1, out=az)


def _radial_bins(r, log_c, inv, n_r):
    """The reference's float32 radial bins of distances r (float32)."""
    with np.errstate(divide="ignore"):
        v = np.log(r)
    v -= log_c
    v *= inv
    np.floor(v, out=v)
    np.clip(v, 0, n_r - 1, out=v)
    return v


#: float32 steps searched on each side of a radial edge (see ``_radial_thresholds``).
_WINDOW = 1 << 11


def _radial_thresholds(log_c, inv, n_r):
    """(n_r - 1,) float32 t_k: the smallest float32 distance the reference puts in radial bin >= k.

    The reference's bin of r (float32 log, subtract, multiply, floor, clip) is computed for every float32
    within ``_WINDOW`` steps of each ideal edge exp(log_c + k / inv), and must rise monotonically from
    k - 1 to k there. Outside the windows it cannot change: 2**11 float32 steps move log r by >= 2**-13,
    i.e. (log r - log_c) * inv by >= 2.9e-4 bins, against float32 errors of ~1e-5 bins (the ideal edge,
    rounded once, lies ~1e-6 bins from the reference's step). Then bin(r) =
    #{k: r >= t_k} for every r. None when the search does not apply (the reference then runs)."""
    out = []
    for k in range(1, n_r):
        with np.errstate(over="ignore", under="ignore"):
            guess = np.float32(np.exp(float(log_c) + k / float(inv)))
        if not (np.isfinite(guess) and guess > 1e-30 and guess < 1e30):
            return None
        b = int(guess.view(np.int32))
        cand = np.arange(b - _WINDOW, b + _WINDOW + 1, dtype=np.int32).view(np.float32)
        bins = _radial_bins(cand, log_c, inv, n_r)
        if not (np.all(np.diff(bins) >= 0) and bins[0] < k <= bins[-1]):
            return None
        out.append(cand[np.argmax(bins >= k)])
    t = np.array(out, dtype=np.float32)
    return t if np.all(np.diff(t) > 0) else None


@functools.cache
def _zero_bins(c: DescriptorConfig):
    """Bins of the reference's atan2 where an offset component is (signed) zero, whose value C99 Annex F
    fixes whatever the other magnitude: the elevation bin of dz = +-0 (-1: the signs of zero disagree),
    and (16,) azimuth bins indexed 8 (dx != 0) + 4 (dy != 0) + 2 signbit(dy) + signbit(dx) (-1: entries
    12..15, never special, or values that vary with the magnitude here)."""
    z = np.array([0.0, -0.0, 0.0, -0.0], dtype=np.float32)
    h = np.array([1.0, 1.0, 0.0, 0.0], dtype=np.float32)
    e = _reference_elevation_bins(h, np.zeros(4, np.float32), z, c)      # dx = h, dy = 0: horizontal h
    e_zero = int(e[0]) if np.all(e == e[0]) else -1
    mags = np.geomspace(1e-7, 1e3, 64).astype(np.float32)
    table = np.full(16, -1, dtype=np.int32)
    for k in range(12):
        sy, sx = (-1.0 if k & 2 else 1.0), (-1.0 if k & 1 else 1.0)
        dy = np.float32(sy) * (mags if k & 4 else np.zeros_like(mags))
        dx = np.float32(sx) * (mags if k & 8 else np.zeros_like(mags))
        a = _reference_azimuth_bins(dx, dy, c)
        if np.all(a == a[0]):
            table[k] = int(a[0])
    return e_zero, table


def _shape_context_fast(X, Y, Z, c: DescriptorConfig, want=None, chunk_pairs: int = 1 << 18):
    """`_shape_context_reference`'s exact float32 result (rows ``want``, None: all) without a
    transcendental function per pair.

    The mean pairwise distance is summed in another order (``_kernels.pair_distance_sum``); when its
    float32 log could depend on that order (the two sums differ by < 1e-9 relative; ~1 % of frames), the
    reference's own sum is taken (`_reference_scale`, one numpy pass over the pairs). Radial bins
    by exact distance thresholds (`_radial_thresholds`), angle bins by a polynomial atan2 with the pairs
    near a bin edge recomputed by the reference's own numpy operations (``_kernels.shape_context_counts``;
    all rows: ``_kernels.shape_context_counts_all``, each unordered pair's shared work once).
    None when a condition fails (the reference then runs)."""
    from models._jit import kernels

    sc_kernels = kernels("models.descriptors._kernels")

    n = len(X)
    if c.sc_radial > 16:
        return None
    D = c.sc_dim
    scale = sc_kernels.pair_distance_sum(X, Y, Z) / (n * (n - 1))
    if not scale > 0:
        return None  # the reference raises its error
    inv = np.float32(c.sc_radial / np.log(c.r_max / c.r_min))
    log_c, lo, hi = (np.float32(np.log(scale * f * c.r_min)) for f in (1.0, 1 - 1e-9, 1 + 1e-9))
    if not log_c == lo == hi:
        log_c = np.float32(np.log(_reference_scale(X, Y, Z, chunk_pairs) * c.r_min))
    thr = _radial_thresholds(log_c, inv, c.sc_radial)
    if thr is None:
        return None
    e_zero, a_zero = _zero_bins(c)
    if want is None:
        R = np.arange(n, dtype=np.int64)
    else:  # and the next rows that spill into a wanted one (see `_spill_rows`)
        R = np.unique(want).astype(np.int64)
        R = np.union1d(R, _spill_rows(X, Y, np.setdiff1d(R + 1, R), c))
    # ~1e-4 of the pairs lie near an edge; a lattice-aligned frame (yaw exactly 0) puts ~10% on one
    amb = np.empty((3, len(R) * n // 4 + 64), dtype=np.int32)
    if want is None:  # every row: each unordered pair's shared work once
        counts, m = sc_kernels.shape_context_counts_all(X, Y, Z, thr, c.sc_elevation, c.sc_azimuth, e_zero, a_zero,
                                                     sc_kernels.SC_TOL, amb)
    else:
        counts, m = sc_kernels.shape_context_counts(X, Y, Z, R, thr, c.sc_elevation, c.sc_azimuth, e_zero, a_zero,
                                                 sc_kernels.SC_TOL, amb)
    if m < 0:
        return None
    P, J, code = amb[0, :m].astype(np.int64), amb[1, :m], amb[2, :m]
    I = R[P]
    bins = (code >> 2).astype(np.int64)
    e_pairs, a_pairs = np.flatnonzero(code & 1), np.flatnonzero(code & 2)
    if len(e_pairs):
        i, j = I[e_pairs], J[e_pairs]
        bins[e_pairs] += _reference_elevation_bins(X[j] - X[i], Y[j] - Y[i], Z[j] - Z[i], c).astype(np.int64) \
            * c.sc_azimuth
    if len(a_pairs):
        i, j = I[a_pairs], J[a_pairs]
        bins[a_pairs] += _reference_azimuth_bins(X[j] - X[i], Y[j] - Y[i], c).astype(np.int64)
    flat = P * D + bins
    spill = np.flatnonzero(bins < 0)  # the reference's flat histogram: bin -1 of row i is row i-1's last
    if len(spill):
        if I[spill].min() == 0:
            return None  # an uncapped -1 bin in row 0: the reference's behaviour (an error) decides
        to = np.searchsorted(R, I[spill] - 1)
        kept = R[np.minimum(to, len(R) - 1)] == I[spill] - 1
        flat[spill] = np.where(kept, to * D + D - 1, -1)
        flat = flat[flat >= 0]
    out = sc_kernels.counts_to_rows(counts, flat, n - 1)
    return out if want is None else out[np.searchsorted(R, want)]


def _spill_rows(X, Y, rows, c: DescriptorConfig) -> np.ndarray:
    """The rows among ``rows`` (< n kept) with a pair in the reference's azimuth bin -1, which its flat
    histogram counts in the previous row's last bin. Only an azimuth within float32 rounding of -pi can
    fall there (dx < 0, dy <= 0, |dy| < 1e-4 |dx|): ``_kernels.near_minus_pi_rows`` finds the candidates, and
    the reference's own atan2 on the candidate's whole row (as the full computation calls it) decides."""
    from models._jit import kernels

    sc_kernels = kernels("models.descriptors._kernels")

    rows = np.ascontiguousarray(rows[rows < len(X)], dtype=np.int64)
    hit = [i for i in rows[sc_kernels.near_minus_pi_rows(X, Y, rows)]
           if (_reference_azimuth_bins(X - X[i], Y - Y[i], c) < 0).any()]
    return np.asarray(hit, dtype=np.int64)
