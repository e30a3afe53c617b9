"""RVR: accuracy and sparsity on known functions, multi-output, sklearn conventions, determinism."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.utils.estimator_checks import check_estimator

from models.estimators.rvm import RVR


def _sinc(n, rng, noise=0.1):
    x = np.sort(rng.uniform(-10, 10, n))[:, None]  # (n, 1)
    return x, np.sinc(x[:, 0] / np.pi) + noise * rng.standard_normal(n)


def _descriptor_like(n, rng):
    """(n, 400) histograms of a rotated, shifted bump (like the cylindrical descriptor) -> (n, 3)."""
    th, u = rng.uniform(0, 2 * np.pi, n), rng.uniform(-1, 1, n)
    phi, r = np.linspace(0, 2 * np.pi, 20, endpoint=False), np.linspace(-1, 1, 20)
    a = np.exp(2 * np.cos(th[:, None] - phi[None]))
    b = np.exp(-((u[:, None] - r[None]) ** 2) / 0.1)
    X = (a[:, :, None] * b[:, None, :]).reshape(n, 400)
    X = X / X.sum(1, keepdims=True) * 400 + 0.3 * rng.standard_normal((n, 400))
    return X, np.column_stack([np.sin(th), np.cos(th), u])


def test_sinc_accurate_and_sparse():
    rng = np.random.default_rng(0)
    x, y = _sinc(200, rng)
    m = RVR(gamma=0.1).fit(x, y)
    xt = np.linspace(-10, 10, 400)[:, None]
    rmse = np.sqrt(np.mean((m.predict(xt) - np.sinc(xt[:, 0] / np.pi)) ** 2))
    assert rmse < 0.05
    assert 3 <= m.n_relevance_vectors_ <= 20
    assert m.relevance_vectors_.shape == (m.n_relevance_vectors_, 1)
    np.testing.assert_array_equal(m.relevance_vectors_, x[m.relevance_indices_])
    assert 0.005 < m.noise_variance_ < 0.02  # true noise variance 0.01
    mean, std = m.predict(xt, return_std=True)
    assert mean.shape == std.shape == (400,)
    assert np.all(std >= np.sqrt(m.noise_variance_) - 1e-12)


def test_three_outputs_share_few_relevance_vectors():
    rng = np.random.default_rng(1)
    X, Y = _descriptor_like(700, rng)
    m = RVR().fit(X[:500], Y[:500])
    P = m.predict(X[500:])
    assert P.shape == (200, 3) and m.coef_.shape == (m.n_relevance_vectors_, 3)
    rmse = np.sqrt(((P - Y[500:]) ** 2).mean(axis=0))
    assert np.all(rmse < 0.1), rmse
    assert m.n_relevance_vectors_ < 100  # of 500
    mean, std = m.predict(X[500:], return_std=True)
    assert std.shape == (200, 3)
    # Calibrated-ish: most errors within 3 predicted std.
    assert np.mean(np.abs(mean - Y[500:]) < 3 * std) > 0.9


def test_fixed_noise_and_single_column_target():
    rng = np.random.default_rng(2)
    x, y = _sinc(150, rng)
    m = RVR(gamma=0.1, noise=0.05).fit(x, y[:, None])
    assert m.predict(x).shape == (150, 1)
    np.testing.assert_allclose(m.noise_variance_, 0.05 * y.var())


def test_clone_pickle_deterministic():
    rng = np.random.default_rng(3)
    x, y = _sinc(120, rng)
    est = RVR(gamma=0.2, max_iter=500)
    c = clone(est)
    assert c.get_params() == est.get_params() and not hasattr(c, "relevance_vectors_")
    a = est.fit(x, y)
    b = clone(est).fit(x, y)
    np.testing.assert_array_equal(a.relevance_indices_, b.relevance_indices_)
    np.testing.assert_array_equal(a.predict(x), b.predict(x))
    r = pickle.loads(pickle.dumps(a))
    np.testing.assert_array_equal(r.predict(x), a.predict(x))


def test_bad_params_raise():
    x, y = _sinc(20, np.random.default_rng(0))
    with pytest.raises(ValueError, match="gamma"):
        RVR(gamma=-1).fit(x, y)
    with pytest.raises(ValueError, match="noise"):
        RVR(noise="guess").fit(x, y)


def test_sklearn_check_estimator():
    results = check_estimator(RVR(), on_fail=None)
    failed = [r["check_name"] for r in results if r["status"] == "failed"]
    assert not failed, failed
