"""PartClassifier: 31 columns always, scaler inside, descriptor config travels; part_centres rules."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from models.body.parts import N_PARTS, PARTS
from models.descriptors.shape_context import DescriptorConfig
from models.estimators.part_classifier import PartClassifier, part_centres


def _data(n, rng, present):
    means = np.random.default_rng(5).gamma(0.5, 1.0, (N_PARTS, 1600))
    y = rng.choice(present, n)
    X = means[y] + 0.5 * rng.standard_normal((n, 1600))
    return X.astype(np.float16), y


def test_rf_probabilities_cover_all_parts():
    rng = np.random.default_rng(0)
    present = np.arange(0, N_PARTS, 2)  # half the parts never occur in training
    X, y = _data(600, rng, present)
    clf = PartClassifier(kind="rf", rf_params={"n_estimators": 20}, n_jobs=1).fit(X, y)
    Xt, yt = _data(200, rng, present)
    p = clf.predict_proba(Xt)
    assert p.shape == (200, N_PARTS)
    np.testing.assert_allclose(p.sum(axis=1), 1)
    assert np.all(p[:, 1::2] == 0)
    assert (clf.predict(Xt) == yt).mean() > 0.8
    assert clf.part_names_ == PARTS and clf.descriptor_config_ == DescriptorConfig()
    assert clf.scaler_ is None
    clf2 = pickle.loads(pickle.dumps(clf))
    np.testing.assert_array_equal(clf2.predict_proba(Xt), p)


def test_svm_uses_scaler():
    rng = np.random.default_rng(1)
    X, y = _data(600, rng, np.arange(N_PARTS))
    clf = PartClassifier(kind="svm").fit(X, y)
    Xt, yt = _data(300, rng, np.arange(N_PARTS))
    p = clf.predict_proba(Xt)
    assert p.shape == (300, N_PARTS) and clf.scaler_ is not None
    np.testing.assert_allclose(p.sum(axis=1), 1)
    assert (p.argmax(1) == yt).mean() > 0.6


def test_bad_inputs():
    with pytest.raises(ValueError, match="part indices"):
        PartClassifier().fit(np.zeros((3, 1600)), [0, 1, 31])
    with pytest.raises(ValueError, match="descriptor config gives 1600"):
        PartClassifier().fit(np.zeros((3, 10)), [0, 1, 2])
    with pytest.raises(ValueError, match="kind"):
        PartClassifier(kind="knn").fit(np.zeros((3, 1600)), [0, 1, 2])


def test_part_centres_weighted_and_top_k():
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(50, 3))
    proba = np.full((50, N_PARTS), 0.01)
    proba[:25, 0] = 0.9  # first 25 voxels: part 0
    proba[25:, 1] = 0.5  # the rest: part 1
    proba[25:, 1] += np.linspace(0, 0.3, 25)
    proba[40:45, 2] = 0.4  # part 2 never wins; its top-5 voxels are 40..44
    c = part_centres(pts, proba, k=5)
    assert c.shape == (N_PARTS, 3)
    np.testing.assert_allclose(c[0], pts[:25].mean(0))
    w = proba[25:, 1]
    np.testing.assert_allclose(c[1], (w[:, None] * pts[25:]).sum(0) / w.sum())
    np.testing.assert_allclose(c[2], pts[40:45].mean(0))
    with pytest.raises(ValueError, match="proba"):
        part_centres(pts, proba[:, :5])


def test_forest_grown_in_batches_equals_one_fit():
    """The forest is grown 25 trees at a time (for its progress bar): the same trees as one fit."""
    from sklearn.ensemble import RandomForestClassifier

    rng = np.random.default_rng(4)
    X, y = _data(400, rng, np.arange(N_PARTS))
    params = {"n_estimators": 60, "max_features": 10, "max_depth": 8}
    clf = PartClassifier(kind="rf", rf_params=params, random_state=3).fit(X, y)
    ref = RandomForestClassifier(random_state=3, **params).fit(np.asarray(X, dtype=np.float32), y)
    assert len(clf.estimator_.estimators_) == 60 and clf.estimator_.warm_start is False
    for a, b in zip(clf.estimator_.estimators_, ref.estimators_, strict=True):
        np.testing.assert_array_equal(a.tree_.threshold, b.tree_.threshold)
        np.testing.assert_array_equal(a.tree_.feature, b.tree_.feature)


def test_tempered_class_weight_power_one_is_sklearns_balanced_forest(tmp_path):
    from sklearn.ensemble import RandomForestClassifier

    from models.estimators.part_classifier import tempered_class_weight

    rng = np.random.default_rng(6)
    present = np.arange(N_PARTS)
    X, y = _data(500, rng, present)
    y[:200] = 3  # one class dominates
    w0, w1 = tempered_class_weight(y, 0.0), tempered_class_weight(y, 1.0)
    assert set(w0.values()) == {1.0}
    counts = np.bincount(y, minlength=N_PARTS)
    assert w1[3] == pytest.approx(len(y) / (N_PARTS * counts[3])) and w1[3] < tempered_class_weight(y, 0.5)[3] < 1
    params = {"n_estimators": 30, "max_features": 10, "max_depth": 8}
    clf = PartClassifier(kind="rf", rf_params={**params, "class_weight": 1.0}, random_state=2).fit(X, y)
    ref = RandomForestClassifier(random_state=2, class_weight="balanced", **params).fit(np.asarray(X, np.float32), y)
    for a, b in zip(clf.estimator_.estimators_, ref.estimators_, strict=True):
        np.testing.assert_array_equal(a.tree_.feature, b.tree_.feature)
        np.testing.assert_allclose(a.tree_.value, b.tree_.value, rtol=1e-12)
    from models.store import serialize

    assert serialize.dump(clf, tmp_path / "m.npz").stat().st_size > 0  # the saved parameters stay JSON
