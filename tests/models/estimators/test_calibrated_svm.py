"""Calibrated one-vs-rest SVM: IRLS against sklearn, probabilities, accuracy, absent classes."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.linear_model import LogisticRegression
from sklearn.utils.estimator_checks import check_estimator

from models.estimators.calibrated_svm import OneVsRestCalibratedSVM, fit_logistic_irls, platt_targets

N_PARTS = 31


def _unpenalised_logistic():
    try:
        return LogisticRegression(C=np.inf, tol=1e-12, max_iter=10_000)
    except TypeError:  # pragma: no cover
        return LogisticRegression(penalty=None, tol=1e-12, max_iter=10_000)


def _parts(n, rng, missing=()):
    """(n, 40) well-separated Gaussian clusters, labels 0..30 except ``missing``."""
    labels = np.setdiff1d(np.arange(N_PARTS), missing)
    centers = np.random.default_rng(123).standard_normal((N_PARTS, 40)) * 4.0
    y = rng.choice(labels, n)
    return centers[y] + rng.standard_normal((n, 40)), y


def test_irls_matches_sklearn_logistic():
    rng = np.random.default_rng(0)
    y = rng.random(800) < 0.3
    f = np.where(y, 1.0, -1.0) * 0.8 + rng.standard_normal(800)  # overlapping 1-D decisions
    A, B = fit_logistic_irls(f, y, smooth=False)
    lr = _unpenalised_logistic().fit(f[:, None], y)
    # sklearn: p = 1 / (1 + exp(-(w f + b)))  ->  A = -w, B = -b
    np.testing.assert_allclose([A, B], [-lr.coef_[0, 0], -lr.intercept_[0]], atol=1e-4)
    assert A < 0  # larger decision -> more likely positive


def test_irls_smoothed_targets_are_the_optimum_and_finite_on_separable():
    rng = np.random.default_rng(1)
    y = rng.random(300) < 0.5
    f = np.where(y, 2.0, -2.0) + 0.1 * rng.standard_normal(300)  # separable
    A, B = fit_logistic_irls(f, y, smooth=True)
    assert np.isfinite([A, B]).all() and A < 0
    t = platt_targets(y)

    def loss(a, b):
        z = a * f + b
        return np.sum(t * np.logaddexp(0, z) + (1 - t) * np.logaddexp(0, -z))

    best = loss(A, B)
    for da, db in [(1e-3, 0), (-1e-3, 0), (0, 1e-3), (0, -1e-3)]:
        assert loss(A + da, B + db) > best


def test_proba_sums_to_one_and_accuracy_on_31_parts():
    rng = np.random.default_rng(2)
    X, y = _parts(3100, rng)
    Xt, yt = _parts(1000, rng)
    m = OneVsRestCalibratedSVM(C=1.0, classes=range(N_PARTS)).fit(X, y)
    P = m.predict_proba(Xt)
    assert P.shape == (1000, N_PARTS)
    np.testing.assert_allclose(P.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(P >= 0)
    assert np.mean(m.predict(Xt) == yt) > 0.95
    np.testing.assert_array_equal(m.predict(Xt), m.classes_[P.argmax(axis=1)])


def test_absent_class_gets_zero_probability():
    rng = np.random.default_rng(3)
    X, y = _parts(2000, rng, missing=(7, 20))
    m = OneVsRestCalibratedSVM(classes=list(range(N_PARTS))).fit(X, y)
    assert m.classes_.tolist() == list(range(N_PARTS))
    assert m.present_.sum() == N_PARTS - 2
    Xt, _ = _parts(500, rng)  # includes samples that really are parts 7 and 20
    P = m.predict_proba(Xt)
    assert np.all(P[:, [7, 20]] == 0.0)
    np.testing.assert_allclose(P.sum(axis=1), 1.0, atol=1e-12)
    assert not np.isin(m.predict(Xt), [7, 20]).any()
    with pytest.raises(ValueError, match="not in classes"):
        OneVsRestCalibratedSVM(classes=range(5)).fit(X, y)


def test_cross_fitted_calibration_and_two_classes():
    rng = np.random.default_rng(4)
    X, y = _parts(600, rng)
    y2 = (y % 2).astype(int)
    m = OneVsRestCalibratedSVM(calibration_cv=3, random_state=0).fit(X, y2)
    P = m.predict_proba(X)
    assert P.shape == (600, 2) and np.isfinite(m.calibration_).all()
    np.testing.assert_allclose(P.sum(axis=1), 1.0)
    m31 = OneVsRestCalibratedSVM(calibration_cv=3, random_state=0).fit(X, y)
    assert np.mean(m31.predict(X) == y) > 0.9


def test_clone_pickle_round_trip():
    rng = np.random.default_rng(5)
    X, y = _parts(800, rng)
    est = OneVsRestCalibratedSVM(C=0.5, classes=range(N_PARTS))
    assert clone(est).get_params() == est.get_params()
    est.fit(X, y)
    r = pickle.loads(pickle.dumps(est))
    np.testing.assert_array_equal(r.predict_proba(X), est.predict_proba(X))


def test_sklearn_check_estimator():
    results = check_estimator(OneVsRestCalibratedSVM(), on_fail=None)
    failed = [r["check_name"] for r in results if r["status"] == "failed"]
    assert not failed, failed


def test_per_class_fits_match_the_multiclass_call_and_are_reproducible_across_processes():
    """Per-class binary SVMs solve liblinear's own one-vs-rest problems (only the random pass order
    differs, so within tol), and the result does not depend on the number of processes."""
    rng = np.random.default_rng(8)
    X, y = _parts(1500, rng)
    kw = {"C": 0.05, "dual": True, "tol": 1e-6, "max_iter": 5000, "random_state": 0}
    one = OneVsRestCalibratedSVM(per_class=False, **kw).fit(X, y)
    per = OneVsRestCalibratedSVM(per_class=True, **kw).fit(X, y)
    par = OneVsRestCalibratedSVM(per_class=True, n_jobs=2, **kw).fit(X, y)
    np.testing.assert_allclose(per.coef_, one.coef_, atol=1e-3 * np.abs(one.coef_).max())
    assert np.mean(per.predict(X) == one.predict(X)) > 0.995
    np.testing.assert_array_equal(par.coef_, per.coef_)
    np.testing.assert_array_equal(par.calibration_, per.calibration_)
    assert per.n_iter_per_class_.shape == (N_PARTS,) and per.n_iter_ == per.n_iter_per_class_.max()
