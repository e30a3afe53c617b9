import math

import numpy as np
import pytest

from models.body.rotations import yaw_matrix
from models.descriptors.shape_context import (
    DescriptorConfig,
    cylindrical_descriptor,
    sample_voxels,
    shape_context,
)


def _body(rng, n=6000):
    """A crude asymmetric 'person': torso, head, one raised arm, on z = 0, facing -Y (metres)."""
    torso = rng.normal(size=(n // 2, 3)) * [0.15, 0.1, 0.3] + [0.0, 0.0, 1.1]
    head = rng.normal(size=(n // 6, 3)) * 0.08 + [0.0, 0.0, 1.65]
    arm = np.c_[rng.uniform(0.2, 0.7, n // 6), rng.normal(0, 0.03, n // 6), rng.normal(1.4, 0.03, n // 6)]
    legs = np.c_[rng.choice([-0.1, 0.1], n // 6) + rng.normal(0, 0.04, n // 6),
                 rng.normal(-0.05, 0.04, n // 6), rng.uniform(0.0, 0.8, n // 6)]
    return np.concatenate([torso, head, arm, legs])


def _reference_sc(q, cfg):
    """Scalar per-pair shape context in the body frame q (n, 3): the definition, written plainly."""
    n = len(q)
    d = q[None] - q[:, None]
    r = np.linalg.norm(d, axis=2)
    s = r.sum() / (n * (n - 1))
    dlog = math.log(cfg.r_max / cfg.r_min) / cfg.sc_radial
    out = np.zeros((n, cfg.sc_dim))
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            dx, dy, dz = d[i, j]
            rb = min(max(math.floor(math.log(r[i, j] / (s * cfg.r_min)) / dlog), 0), cfg.sc_radial - 1)
            el = math.atan2(dz, math.hypot(dx, dy))
            eb = min(math.floor((el + math.pi / 2) * cfg.sc_elevation / math.pi), cfg.sc_elevation - 1)
            ab = min(math.floor((math.atan2(dy, dx) + math.pi) * cfg.sc_azimuth / (2 * math.pi)),
                     cfg.sc_azimuth - 1)
            out[i, (rb * cfg.sc_elevation + eb) * cfg.sc_azimuth + ab] += 1
    return out / (n - 1)


def test_cylindrical_hand_checked():
    # centroid (0, 0); z range [0, 2]; radius = max distance from axis = sqrt(0.5)
    pts = np.array([[0.5, 0.5, 0.0], [-0.5, -0.5, 1.0], [0.0, 0.0, 1.9]])
    h = cylindrical_descriptor(pts)
    assert h.shape == (400,) and h.sum() == pytest.approx(1.0)
    # p0: axial 0, radial 4 (rho = R), angle 45 deg -> (pi/4 + pi) / (pi/4) = 5
    # p1: axial 5, radial 4, angle -135 deg -> 1; p2: axial 9, radial 0, atan2(0, 0) = 0 -> 4
    expected = {(0 * 5 + 4) * 8 + 5, (5 * 5 + 4) * 8 + 1, (9 * 5 + 0) * 8 + 4}
    assert set(np.flatnonzero(h)) == expected
    np.testing.assert_allclose(h[sorted(expected)], 1 / 3)


def test_cylindrical_is_view_dependent():
    rng = np.random.default_rng(0)
    p = _body(rng)
    c = np.r_[p[:, :2].mean(0), 0.0]
    h0 = cylindrical_descriptor(p)
    h1 = cylindrical_descriptor((p - c) @ yaw_matrix(np.pi / 2).T + c)
    assert np.abs(h0 - h1).sum() > 0.2  # turning the person changes it (that is its job)
    h2 = cylindrical_descriptor(p + [0.7, -0.3, 0.0])  # translation on the floor does not
    np.testing.assert_allclose(h0, h2, atol=1e-12)


def test_shape_context_two_points_hand_checked():
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.2, 0.3]])
    sc = shape_context(pts, np.array([0, 1]), origin=[0, 0, 0], orientation=0.0)
    assert sc.shape == (2, 1600) and sc.dtype == np.float32
    # mean pairwise distance = |d| so r/s = 1: radial bin floor(log(16) / (log(64) / 10)) = 6
    # d = (1, .2, .3): elevation atan2(.3, hypot(1, .2)) = 16.4 deg -> floor((16.4+90)/18) = 5
    # azimuth atan2(.2, 1) = 11.3 deg -> floor((11.3+180)/22.5) = 8; from p1: (-1,-.2,-.3) -> e 4, a 0
    assert np.flatnonzero(sc[0]).tolist() == [6 * 160 + 5 * 16 + 8]
    assert np.flatnonzero(sc[1]).tolist() == [6 * 160 + 4 * 16 + 0]
    np.testing.assert_array_equal(sc.sum(1), [1.0, 1.0])


def test_shape_context_matches_scalar_reference():
    rng = np.random.default_rng(3)
    p = _body(rng, 1200)
    idx = sample_voxels(len(p), 120, rng)
    origin, yaw, cfg = np.array([0.05, 0.0, 1.0]), 0.7, DescriptorConfig()
    got = shape_context(p, idx, origin, yaw, chunk_pairs=1000)  # several chunks
    ref = _reference_sc((p[idx] - origin) @ yaw_matrix(yaw), cfg)
    np.testing.assert_allclose(got, ref, atol=1e-6)


def test_shape_context_invariant_when_frame_rotates_with_hull():
    rng = np.random.default_rng(1)
    p = _body(rng)
    origin = np.array([0.3, -0.2, 1.0])
    p = p + [0.3, -0.2, 0.0]
    idx = sample_voxels(len(p), 500, np.random.default_rng(7))
    yaw0, turn = 0.4, 1.1
    a = shape_context(p, idx, origin, yaw0)
    rot = (p - origin) @ yaw_matrix(turn).T + origin  # whole hull turns about the vertical through origin
    b = shape_context(rot, idx, origin, yaw0 + turn)
    c = shape_context(rot, idx, origin, yaw_matrix(yaw0 + turn))  # rotation-matrix form agrees
    np.testing.assert_array_equal(b, c)
    # identical up to pairs sitting within float32 rounding of a bin edge
    assert np.abs(a - b).sum() / len(idx) < 1e-3
    stale = shape_context(rot, idx, origin, yaw0)  # frame NOT rotated: the descriptor changes
    assert np.abs(a - stale).sum() / len(idx) > 0.3


def test_shape_context_sample_by_rng_and_validation():
    p = _body(np.random.default_rng(2), 3000)
    a = shape_context(p, np.random.default_rng(5), [0, 0, 1], 0.0, n_samples=300)
    b = shape_context(p, np.random.default_rng(5), [0, 0, 1], 0.0, n_samples=300)
    assert a.shape == (300, 1600)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(a.sum(1), 1.0, rtol=1e-5)
    with pytest.raises(ValueError, match="orientation"):
        shape_context(p, np.arange(10), [0, 0, 1], np.ones((3, 3)))
    with pytest.raises(ValueError, match="indices"):
        shape_context(p, np.array([0, len(p)]), [0, 0, 1], 0.0)
    with pytest.raises(ValueError, match="NaN"):
        shape_context(np.full((5, 3), np.nan), np.arange(5), [0, 0, 1], 0.0)
    with pytest.raises(ValueError, match="empty"):
        cylindrical_descriptor(np.zeros((0, 3)))


def test_sample_voxels():
    rng = np.random.default_rng(0)
    s = sample_voxels(10_000, 2000, rng)
    assert len(np.unique(s)) == 2000 and s.min() >= 0 and s.max() < 10_000
    few = sample_voxels(50, 200, rng)  # fewer points than n: all once, the rest with replacement
    assert len(few) == 200 and set(few.tolist()) == set(range(50))
    with pytest.raises(ValueError):
        sample_voxels(0, 10, rng)


def test_config_round_trip_and_validation():
    cfg = DescriptorConfig(sc_radial=5, n_samples=100)
    assert DescriptorConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.sc_dim == 5 * 10 * 16 and cfg.cyl_dim == 400
    with pytest.raises(ValueError, match="sc_azimuth"):
        DescriptorConfig(sc_azimuth=0)
    with pytest.raises(ValueError, match="r_max"):
        DescriptorConfig(r_min=2.0, r_max=1.0)
    with pytest.raises(ValueError, match="unknown"):
        DescriptorConfig.from_dict({"bins": 3})
    p = _body(np.random.default_rng(4), 500)
    sc = shape_context(p, np.arange(50), [0, 0, 1], 0.0, config=cfg)
    assert sc.shape == (50, 800)


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.9])
def test_compiled_shape_context_equals_numpy_reference_bit_for_bit(yaw):
    """The numba path must give the reference's exact float32 values (datasets store them): on a voxel
    lattice (yaw 0 puts many pairs exactly on bin edges: dx = 0, dy = 0, dz = 0, |dx| = |dy|), and on a
    small hull drawn with replacement (duplicate samples vote at r = 0)."""
    g = np.stack(np.meshgrid(np.arange(12), np.arange(8), np.arange(40), indexing="ij"), -1).reshape(-1, 3)
    pts = (g + 0.5) * 0.015 + np.array([-0.1, 0.2, 0.0])
    rng = np.random.default_rng(3)
    origin = pts.mean(axis=0) + [0.01, -0.02, 0.03]
    for sample in (sample_voxels(len(pts), 900, rng), sample_voxels(300, 500, rng)):
        ref = shape_context(pts, sample, origin, yaw, reference=True, chunk_pairs=1 << 15)
        fast = shape_context(pts, sample, origin, yaw, chunk_pairs=1 << 15)
        assert ref.dtype == fast.dtype == np.float32
        assert np.array_equal(ref.view(np.uint32), fast.view(np.uint32))
        assert np.allclose(fast.sum(axis=1), 1.0, atol=1e-5)


def test_compiled_shape_context_runs_without_the_reference_and_bins_edge_pairs_exactly(monkeypatch):
    """A generic yaw on a voxel lattice (plus scattered points) with duplicate samples: the compiled path
    must decide every pair
    itself (the reference never runs), must meet pairs near a bin edge (handed to numpy's operations)
    and the exact zero cases (dz = 0, dx = dy = 0, r = 0), and give the reference's bits."""
    from models.descriptors import _kernels as sc_kernels
    from models.descriptors import shape_context as descriptors

    g = np.stack(np.meshgrid(np.arange(10), np.arange(7), np.arange(30), indexing="ij"), -1).reshape(-1, 3)
    pts = np.r_[(g + 0.5) * 0.015, _body(np.random.default_rng(6), 1200) * 0.2]   # lattice + continuous
    sample = np.sort(np.r_[sample_voxels(len(pts), 1500, np.random.default_rng(5)), [3, 3, 40]])
    origin = pts.mean(axis=0)
    ref = shape_context(pts, sample, origin, 0.61, reference=True)
    seen = []
    counts = sc_kernels.shape_context_counts_all

    def spy(*args):
        out = counts(*args)
        seen.append(out[1])
        return out

    def no_reference(*args):
        raise AssertionError("the reference ran")

    monkeypatch.setattr(sc_kernels, "shape_context_counts_all", spy)
    monkeypatch.setenv("HULLFORGE_JIT", "1")  # the patch is on numba's module, not the build
    monkeypatch.setattr(descriptors, "_shape_context_reference", no_reference)
    fast = shape_context(pts, sample, origin, 0.61)
    assert seen and seen[0] > 0
    assert np.array_equal(ref.view(np.uint32), fast.view(np.uint32))


@pytest.mark.parametrize("yaw", [0.0, 0.61])
def test_all_rows_kernel_equals_the_per_row_kernel(yaw):
    """``shape_context_counts_all`` (each unordered pair's shared work once, in tiles) must give the per-row
    kernel's counts and the same set of undecided pairs: on a lattice (yaw 0: signed-zero offsets, pairs on
    edges), with duplicate samples (offsets +0 both ways, not -0), n not a multiple of the tile."""
    from models.descriptors import _kernels as sc_kernels
    from models.descriptors import shape_context as descriptors

    g = np.stack(np.meshgrid(np.arange(10), np.arange(7), np.arange(30), indexing="ij"), -1).reshape(-1, 3)
    pts = np.r_[(g + 0.5) * 0.015, _body(np.random.default_rng(6), 1200) * 0.2]
    sample = np.sort(np.r_[sample_voxels(len(pts), 1300, np.random.default_rng(5)), [3, 3, 3, 40]])
    assert len(sample) % sc_kernels.SC_TILE
    q = ((pts[sample] - pts.mean(0)) @ yaw_matrix(yaw)).astype(np.float32)
    X, Y, Z = (np.ascontiguousarray(q[:, k]) for k in range(3))
    c = descriptors.DEFAULT_CONFIG
    n = len(X)
    scale = sc_kernels.pair_distance_sum(X, Y, Z) / (n * (n - 1))
    thr = descriptors._radial_thresholds(np.float32(np.log(scale * c.r_min)),
                                         np.float32(c.sc_radial / np.log(c.r_max / c.r_min)), c.sc_radial)
    e_zero, a_zero = descriptors._zero_bins(c)
    args = (thr, c.sc_elevation, c.sc_azimuth, e_zero, a_zero, sc_kernels.SC_TOL)
    amb1, amb2 = (np.empty((3, n * n // 4), dtype=np.int32) for _ in range(2))
    c1, m1 = sc_kernels.shape_context_counts(X, Y, Z, np.arange(n, dtype=np.int64), *args, amb1)
    c2, m2 = sc_kernels.shape_context_counts_all(X, Y, Z, *args, amb2)
    assert m1 == m2 > 0 and c1.sum() > 0
    np.testing.assert_array_equal(c1, c2)
    assert set(map(tuple, amb1[:, :m1].T.tolist())) == set(map(tuple, amb2[:, :m2].T.tolist()))
    assert sc_kernels.shape_context_counts_all(X, Y, Z, *args, amb2[:, : m1 - 1])[1] == -1  # overflow reported


def test_polynomial_atan_is_far_inside_the_edge_band():
    """The compiled angle must be within a small fraction of SC_TOL bins of the true angle (float32)."""
    from numba import njit

    from models.descriptors import _kernels as sc_kernels

    f = njit(lambda y, x: sc_kernels._atan_ratio(y, x))
    rng = np.random.default_rng(0)
    y = np.abs(rng.normal(size=3000)).astype(np.float32)
    x = np.abs(rng.normal(size=3000)).astype(np.float32)
    y[:3], x[:3] = [0, 1, 1], [1, 0, 1]
    got = np.array([f(a, b) for a, b in zip(y, x, strict=True)], dtype=np.float64)
    err = np.abs(got - np.arctan2(y.astype(np.float64), x.astype(np.float64))).max()
    bin_rad = np.pi / 10
    assert err < sc_kernels.SC_TOL * bin_rad / 30


def test_radial_thresholds_reproduce_the_reference_bins():
    from models.descriptors.shape_context import _radial_bins, _radial_thresholds

    log_c, inv = np.float32(-3.3), np.float32(10 / np.log(64))
    t = _radial_thresholds(log_c, inv, 10)
    assert t.shape == (9,) and np.all(np.diff(t) > 0)
    near = (t.view(np.int32)[:, None] + np.arange(-300, 301)[None]).ravel().view(np.float32)
    r = np.r_[near, np.float32(0), np.random.default_rng(1).uniform(0, 10, 5000).astype(np.float32)]
    np.testing.assert_array_equal((r[:, None] >= t[None]).sum(1), _radial_bins(r, log_c, inv, 10))


@pytest.mark.parametrize("yaw", [0.0, 0.61])
def test_shape_context_rows_are_the_full_results_rows(yaw):
    """rows= bins only the chosen rows' pairs, bit-identical to those rows of the full result, in any order
    with repeats; on a lattice at yaw 0 many pairs sit on bin edges (the reference decides them)."""
    g = np.stack(np.meshgrid(np.arange(10), np.arange(7), np.arange(30), indexing="ij"), -1).reshape(-1, 3)
    pts = np.r_[(g + 0.5) * 0.015, _body(np.random.default_rng(6), 1200) * 0.2]
    sample = np.sort(np.r_[sample_voxels(len(pts), 900, np.random.default_rng(5)), [3, 3, 40]])
    origin = pts.mean(axis=0)
    full = shape_context(pts, sample, origin, yaw, reference=True)
    rows = np.r_[np.random.default_rng(1).choice(len(sample), 120, replace=False), 0, len(sample) - 1, 7, 7]
    for reference in (False, True):
        got = shape_context(pts, sample, origin, yaw, rows=rows, reference=reference)
        assert got.shape == (len(rows), full.shape[1])
        assert np.array_equal(got.view(np.uint32), full[rows].view(np.uint32))
    with pytest.raises(ValueError, match="rows must be"):
        shape_context(pts, sample, origin, yaw, rows=[len(sample)])


def test_shape_context_rows_count_the_spill_of_the_next_row(monkeypatch):
    """The reference's flat histogram puts row i+1's bin -1 into row i's last bin: rows= must count it
    when row i is wanted and row i+1 is not. float32 rounding makes that (nearly) never happen, so the
    reference's azimuth bin is forced to -1 within 1e-4 rad of -pi and the kernel made to hand those pairs
    back (wide tol); companions placed just below and behind some samples (first radial and elevation
    bins, dy of a few float32 ulp) give such pairs."""
    from models.descriptors import shape_context as descriptors

    base = _body(np.random.default_rng(3), 600) * 0.2
    rows_with = np.arange(20, 600, 23)  # these rows get a companion at (-2 mm, -60 nm, -8 mm)
    pts = np.r_[base, base[rows_with] + [-0.002, -6e-8, -0.008]]
    sample, origin, yaw = np.arange(len(pts)), np.zeros(3), 0.0
    real = descriptors._reference_azimuth_bins
    clean = shape_context(pts, sample, origin, yaw)

    def forced(dx, dy, c):
        a = real(dx, dy, c)
        return np.where((dx < 0) & (dy < 0) & (dy > -1e-4 * -dx), -1, a).astype(a.dtype)

    monkeypatch.setattr(descriptors, "_reference_azimuth_bins", forced)
    from models.descriptors import _kernels as sc_kernels

    monkeypatch.setattr(sc_kernels, "SC_TOL", 0.01)
    monkeypatch.setenv("HULLFORGE_JIT", "1")  # the patch is on numba's module, not the build
    full = shape_context(pts, sample, origin, yaw)
    moved = np.intersect1d(np.flatnonzero((full != clean).any(axis=1)), rows_with - 1)
    assert len(moved) >= 10  # the forced spill moved counts into the previous rows
    rows = np.r_[moved, 5]
    got = shape_context(pts, sample, origin, yaw, rows=rows)
    assert np.array_equal(got.view(np.uint32), full[rows].view(np.uint32))


def test_order_dependent_scale_takes_the_references_sum_not_the_reference(monkeypatch):
    """~1 % of frames have a mean pair distance whose float32 log depends on the summation order: the
    fast path then takes the reference's own sum (one pass) instead of running the whole reference."""
    from models.descriptors import _kernels as sc_kernels
    from models.descriptors import shape_context as descriptors

    c = descriptors.DEFAULT_CONFIG
    for seed in range(3000):
        pts = _body(np.random.default_rng(seed), 150) * 0.2
        q = pts.astype(np.float32)
        X, Y, Z = (np.ascontiguousarray(q[:, k]) for k in range(3))
        s = sc_kernels.pair_distance_sum(X, Y, Z) / (150 * 149)
        if len({np.float32(np.log(s * f * c.r_min)) for f in (1.0, 1 - 1e-9, 1 + 1e-9)}) > 1:
            break
    else:
        pytest.fail("no order-dependent scale in 3000 point sets")
    ref = shape_context(pts, np.arange(150), np.zeros(3), 0.0, reference=True)
    monkeypatch.setattr(descriptors, "_shape_context_reference", lambda *a: pytest.fail("the reference ran"))
    fast = shape_context(pts, np.arange(150), np.zeros(3), 0.0)
    assert np.array_equal(ref.view(np.uint32), fast.view(np.uint32))
    rows = np.array([3, 0, 149, 3])
    assert np.array_equal(shape_context(pts, np.arange(150), np.zeros(3), 0.0, rows=rows), ref[rows])


def test_radial_threshold_window_finds_the_edges_a_wider_window_finds(monkeypatch):
    """The search window around each ideal edge (``_WINDOW`` float32 steps) is wide enough: over many
    scales the thresholds are those a window 8x as wide finds, never None."""
    from models.descriptors import shape_context as descriptors

    rng = np.random.default_rng(0)
    inv = np.float32(10 / np.log(64))
    cases = [np.float32(v) for v in rng.uniform(-6.0, 1.0, 150)]
    narrow = [descriptors._radial_thresholds(c, inv, 10) for c in cases]
    monkeypatch.setattr(descriptors, "_WINDOW", descriptors._WINDOW * 8)
    for c, a in zip(cases, narrow, strict=True):
        b = descriptors._radial_thresholds(c, inv, 10)
        assert a is not None and np.array_equal(a, b)
