"""The compact tree encoding of ``hullforge-npz/2``: a forest comes back predicting bit for bit as saved (by
scikit-learn's walk and by the compiled FlatForest), every node field equal but the thresholds, which are
the largest float32 below (the same decision for every float32 input), in a file a fraction of the size."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
from sklearn.ensemble import RandomForestClassifier
from sklearn.tree import DecisionTreeClassifier

from models.estimators.forest import FlatForest
from models.store import serialize

FIELDS = ("children_left", "children_right", "feature", "impurity", "n_node_samples", "weighted_n_node_samples",
          "missing_go_to_left")


def _data(n, seed, d=120, classes=31):
    rng = np.random.default_rng(seed)
    X = rng.random((n, d)).astype(np.float32)
    X[X < 0.6] = 0
    return X, rng.integers(0, classes, n)


def _tags(path):
    with np.load(path) as z:
        text = z[serialize.STATE_MEMBER].tobytes().decode()
    return json.loads(text)["format"], text.count('"$sklearn_tree"'), text.count('"$sklearn_tree_compact"')


def _same_trees(a, b, *, rounded=True):
    for ta, tb in zip(a.estimators_ if hasattr(a, "estimators_") else [a],
                      b.estimators_ if hasattr(b, "estimators_") else [b], strict=True):
        ta, tb = ta.tree_, tb.tree_
        assert (ta.node_count, ta.max_depth) == (tb.node_count, tb.max_depth)
        for f in FIELDS:
            np.testing.assert_array_equal(getattr(ta, f), getattr(tb, f), err_msg=f)
        np.testing.assert_array_equal(ta.value, tb.value)
        inner = tb.children_left != -1
        want = serialize.round_down_f32(tb.threshold[inner]) if rounded else tb.threshold[inner]
        np.testing.assert_array_equal(ta.threshold[inner], want)
        np.testing.assert_array_equal(ta.threshold[~inner], tb.threshold[~inner])


def test_round_down_gives_the_same_decision_for_every_float32_input():
    """x <= t  <=>  x <= t' (t' the largest float32 <= t) for the float32 neighbours of each threshold, on
    midpoints of float32 pairs (what scikit-learn's splitter stores), exact float32 values, random
    float64 and values beyond the float32 range."""
    rng = np.random.default_rng(0)
    a = rng.normal(0, 3, 4000).astype(np.float32)
    b = np.nextafter(a, np.float32(np.inf))
    thr = np.concatenate([(a.astype(np.float64) + b) / 2, a.astype(np.float64), rng.normal(0, 1e3, 4000),
                          [1e39, -1e38, 3.4028234663852886e38, 0.0, -0.0, 5e-324, -5e-324, 1e-45]])
    t32 = serialize.round_down_f32(thr)
    assert t32.dtype == np.float32
    with np.errstate(over="ignore"):
        up = np.nextafter(t32, np.float32(np.inf))                 # inf above the largest float32
    assert (t32.astype(np.float64) <= thr).all() and (up.astype(np.float64) > thr).all()   # the largest below
    x = np.stack([t32, up, np.nextafter(t32, np.float32(-np.inf)), np.nextafter(up, np.float32(np.inf))])
    x = np.concatenate([x, rng.normal(0, 3, (4, len(thr))).astype(np.float32)])
    np.testing.assert_array_equal(x.astype(np.float64) <= thr, x <= t32)
    with np.errstate(over="ignore"):
        nearest = thr.astype(np.float32)
    assert ((x.astype(np.float64) <= thr) != (x <= nearest)).any()      # rounding to nearest is not the same
    np.testing.assert_array_equal(serialize.round_down_f32(np.array([1e39, -1e39])),
                                  np.array([np.finfo(np.float32).max, -np.inf], np.float32))


def test_a_bootstrap_forest_round_trips_bit_for_bit_in_a_tenth_of_the_file(tmp_path):
    X, y = _data(6000, 0)
    rf = RandomForestClassifier(n_estimators=6, max_samples=4000, random_state=0, n_jobs=1).fit(X, y)
    compact = serialize.dump(rf, tmp_path / "c.npz")
    full = serialize.dump(rf, tmp_path / "f.npz", compact=False)
    assert _tags(compact) == (serialize.FORMAT, 0, 6) and _tags(full) == (serialize.FORMATS[0], 6, 0)
    assert compact.stat().st_size * 15 < full.stat().st_size, (compact.stat().st_size, full.stat().st_size)
    with zipfile.ZipFile(compact) as z, zipfile.ZipFile(full) as zf:
        assert {i.compress_type for i in z.infolist()} == {zipfile.ZIP_DEFLATED}
        assert {i.compress_type for i in zf.infolist()} == {zipfile.ZIP_STORED}
    back, old = serialize.load(compact), serialize.load(full)
    _same_trees(back, rf)
    _same_trees(old, rf, rounded=False)
    Xt, _ = _data(3000, 1)
    Xt[::7, 3] = np.nan                                              # missing values follow missing_go_to_left
    Xt[:, :40] = np.round(Xt[:, :40], 2)                             # inputs on and next to the thresholds
    p = rf.predict_proba(Xt)
    np.testing.assert_array_equal(back.predict_proba(Xt), p)
    np.testing.assert_array_equal(FlatForest.from_sklearn(back).predict_proba(Xt), p)
    np.testing.assert_array_equal(back.apply(Xt), rf.apply(Xt))
    np.testing.assert_array_equal(back.feature_importances_, rf.feature_importances_)
    Xth = np.concatenate([est.tree_.threshold[est.tree_.children_left != -1] for est in rf.estimators_])
    on = np.tile(Xth.astype(np.float32)[:, None], (1, X.shape[1]))     # every threshold's float32, every feature
    np.testing.assert_array_equal(back.predict_proba(on), rf.predict_proba(on))
    assert serialize.dump(back, tmp_path / "again.npz").read_bytes() == compact.read_bytes()


@pytest.mark.parametrize("params,stored", [
    ({"criterion": "entropy"}, "impurity"),                     # not the Gini index of the counts: stored
    ({"max_leaf_nodes": 40}, "left"),                          # best-first: a left child is not the next node
])
def test_trees_whose_fields_are_not_derived_store_them(tmp_path, params, stored):
    X, y = _data(2000, 2)
    rf = RandomForestClassifier(n_estimators=3, random_state=0, n_jobs=1, **params).fit(X, y)
    path = serialize.dump(rf, tmp_path / "m.npz")
    assert _tags(path)[2] == 3
    with np.load(path) as z:
        assert any(k.startswith(f"ctree.{stored}.") for k in z.files)
    back = serialize.load(path)
    _same_trees(back, rf)
    np.testing.assert_array_equal(back.predict_proba(X), rf.predict_proba(X))


def test_leaves_that_are_not_counts_keep_the_full_node_table(tmp_path):
    """Non-integer sample weights (what a class-weight power gives) make leaf weights non-integer: not
    counts, so the tree is written in full (exact thresholds too) inside a hullforge-npz/2 file."""
    X, y = _data(1500, 3)
    sw = np.random.default_rng(3).uniform(0.5, 1.5, len(y))
    rf = DecisionTreeClassifier(max_depth=8, random_state=0).fit(X, y, sample_weight=sw)
    path = serialize.dump(rf, tmp_path / "m.npz")
    assert _tags(path) == (serialize.FORMAT, 1, 0)
    back = serialize.load(path)
    _same_trees(back, rf, rounded=False)
    np.testing.assert_array_equal(back.predict_proba(X), rf.predict_proba(X))


def test_a_single_leaf_tree_and_a_lone_tree_round_trip(tmp_path):
    X, _ = _data(50, 4)
    stump = DecisionTreeClassifier().fit(X, np.zeros(50, int))
    tree = DecisionTreeClassifier(max_depth=5, random_state=0).fit(*_data(400, 5))
    for i, est in enumerate((stump, tree)):
        path = serialize.dump(est, tmp_path / f"t{i}.npz")
        assert _tags(path)[2] == 1
        back = serialize.load(path)
        _same_trees(back, est)
        np.testing.assert_array_equal(back.predict_proba(X), est.predict_proba(X))
