"""Weighted mean-shift (eq. 2): modes on confident clusters, vectorised == per part, fallback, bandwidths."""

from __future__ import annotations

import numpy as np
import pytest

from models.fit.meanshift import DEFAULT_BANDWIDTH, fit_bandwidths, mean_shift, start_points


def _two_blobs(rng, n_a=400, n_b=400, sep=0.4):
    a = rng.normal(0, 0.03, (n_a, 3))
    b = rng.normal(0, 0.03, (n_b, 3)) + [sep, 0, 0]
    x = np.vstack([a, b])
    p = np.zeros((len(x), 2))
    p[:n_a, 0] = 0.8          # part 0: confidently blob a ...
    p[n_a:, 0] = 0.2          # ... confused with blob b at low probability
    p[:, 1] = 1 - p[:, 0]
    return x, p


def test_mode_sits_on_confident_cluster_where_the_mean_does_not():
    x, p = _two_blobs(np.random.default_rng(0))
    mean = start_points(x, p)[0]
    c, conf = mean_shift(x, p, 0.065)
    assert np.linalg.norm(mean) > 0.07                      # the weighted mean is pulled to b
    assert np.linalg.norm(c[0]) < 0.01                      # the mode is on a
    assert np.linalg.norm(c[1] - [0.4, 0, 0]) < 0.01
    assert conf.shape == (2,) and np.all(conf > 0)


def test_vectorised_equals_one_part_at_a_time():
    rng = np.random.default_rng(1)
    x = rng.uniform(-0.5, 0.5, (600, 3))
    p = rng.dirichlet(np.ones(5), size=600)
    h = np.array([0.05, 0.065, 0.1, 0.2, 0.03])
    c, conf = mean_shift(x, p, h)
    for i in range(5):
        ci, confi = mean_shift(x, p[:, [i]], h[i])
        np.testing.assert_allclose(c[i], ci[0], atol=1e-6)
        np.testing.assert_allclose(conf[i], confi[0], rtol=1e-6)


def test_part_without_probability_starts_from_its_top_voxels():
    rng = np.random.default_rng(2)
    x = rng.uniform(-1, 1, (300, 3))
    p = np.zeros((300, 2))
    p[:, 0] = 1.0
    top = [7, 40, 41, 99, 200]
    p[top, 1] = 1e-9 * np.arange(1, 6)                      # almost nothing
    c, _ = mean_shift(x, p)
    assert np.all(np.isfinite(c))
    assert np.linalg.norm(start_points(x, p)[1] - x[top].mean(0)) < 1e-9


def test_bad_inputs_name_the_field():
    with pytest.raises(ValueError, match="points"):
        mean_shift(np.zeros((0, 3)), np.zeros((0, 31)))
    with pytest.raises(ValueError, match="probs"):
        mean_shift(np.zeros((4, 3)), np.zeros((3, 31)))
    with pytest.raises(ValueError, match="bandwidth"):
        mean_shift(np.zeros((4, 3)), np.ones((4, 2)), bandwidth=-1)


def test_fit_bandwidths_picks_the_width_that_minimises_error():
    rng = np.random.default_rng(3)
    frames = []
    for _ in range(3):
        x, p = _two_blobs(rng)
        frames.append((x, p, np.array([[0.0, 0, 0], [0.4, 0, 0]])))
    h = fit_bandwidths(frames)
    assert h.shape == (2,)

    def err(hh):
        return np.mean([np.linalg.norm(mean_shift(x, p, hh)[0] - t, axis=1) for x, p, t in frames], 0)

    assert np.all(err(h) <= err(np.full(2, 0.2)) + 1e-9)
    assert np.all(fit_bandwidths([]) == DEFAULT_BANDWIDTH)


def test_compiled_mean_shift_equals_numpy_reference():
    """Same iteration, other summation order: centres to 1e-10 m, confidences to 1e-10 relative, with
    dense weights, exactly-zero weights (skipped by the kernel), a part without weight and a given start."""
    rng = np.random.default_rng(5)
    x = rng.normal(size=(1500, 3)) * [0.15, 0.1, 0.5] + [0, 0, 1]
    lab = rng.integers(0, 31, len(x))
    dense = 0.8 * np.eye(31)[lab] + 0.2 * rng.dirichlet(np.full(31, 0.3), size=len(x))
    sparse = np.eye(31)[lab] * 0.7 + 0.3 * np.eye(31)[(lab + 1) % 31]
    sparse[:, 30] = 0.0
    for probs, start in ((dense, None), (sparse, None), (sparse, x[:31] + 0.01)):
        a, ca = mean_shift(x, probs, np.linspace(0.03, 0.1, 31), start=start)
        b, cb = mean_shift(x, probs, np.linspace(0.03, 0.1, 31), start=start, reference=True)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-10)
        np.testing.assert_allclose(ca, cb, rtol=1e-10, atol=1e-300)


def test_compiled_exp_matches_libm():
    """The kernel's vectorised exp: relative error < 1e-14 on [-708, 0], 0 below (libm: < 3e-308)."""
    from models.fit import _meanshift_kernels as meanshift_kernels

    a = np.r_[0.0, -1e-300, -np.geomspace(1e-12, 708, 20000), -708.0, -709.0, -1e4]
    out, bits = np.empty_like(a), np.empty(len(a), dtype=np.int64)
    meanshift_kernels.exp_nonpositive(a, out, bits)
    ok = a >= -708
    np.testing.assert_allclose(out[ok], np.exp(a[ok]), rtol=1e-14, atol=0)
    assert out[0] == 1.0 and np.all(out[~ok] == 0.0)


def _hand_and_body(rng):
    """A small confident cluster (a hand, 30 voxels at 0.6) and a body of 2000 voxels where the hand part
    keeps 5 %: the thin tail outweighs the cluster (100 vs 18)."""
    body = rng.normal(0, 0.12, (2000, 3))
    hand = rng.normal(0, 0.02, (30, 3)) + [0.6, 0.0, 0.0]
    x = np.vstack([body, hand])
    p = np.zeros((len(x), 2))
    p[:2000, 0], p[2000:, 0] = 0.05, 0.6
    p[:, 1] = 1 - p[:, 0]
    return x, p, np.array([[0.6, 0.0, 0.0], [0.0, 0.0, 0.0]])


def test_probability_threshold_keeps_a_small_part_off_the_body():
    from models.fit.meanshift import fit_min_prob

    x, p, targets = _hand_and_body(np.random.default_rng(3))
    off, _ = mean_shift(x, p, 0.2)
    on, _ = mean_shift(x, p, 0.2, min_prob=np.array([0.1, 0.0]))
    assert np.linalg.norm(off[0] - targets[0]) > 0.3               # the tail wins without a threshold
    assert np.linalg.norm(on[0] - targets[0]) < 0.03               # the cluster with one
    scalar, _ = mean_shift(x, p, 0.2, min_prob=0.1)
    np.testing.assert_allclose(scalar[0], on[0])                   # per part == scalar for that part
    frames = [(x, p, targets) for x, p, targets in (_hand_and_body(np.random.default_rng(s)) for s in range(3))]
    lo, h = fit_min_prob(frames)
    assert lo.shape == h.shape == (2,) and lo[0] >= 0.1            # the threshold is learnt from the frames
    c, _ = mean_shift(x, p, h, min_prob=lo)
    assert np.linalg.norm(c[0] - targets[0]) < 0.03
