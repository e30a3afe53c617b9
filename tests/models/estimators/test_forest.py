"""FlatForest (numba) equals scikit-learn's RandomForestClassifier.predict_proba to the last bit."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.ensemble import RandomForestClassifier

from models.estimators import forest as forest_mod
from models.estimators.forest import FlatForest
from models.estimators.part_classifier import PartClassifier


def _data(n, seed, d=60, k=7):
    rng = np.random.default_rng(seed)
    means = rng.gamma(0.5, 1.0, (k, d))
    y = rng.integers(0, k, n)
    return np.maximum(means[y] + rng.standard_normal((n, d)) - 0.2, 0).astype(np.float32), y


@pytest.fixture(scope="module")
def rf():
    X, y = _data(1500, 0)
    return RandomForestClassifier(n_estimators=40, max_features=5, max_depth=12, min_samples_leaf=3,
                                  random_state=0, n_jobs=1).fit(X, y)


def test_equals_sklearn_bitwise_including_nan_and_ties(rf):
    flat = FlatForest.from_sklearn(rf)
    X, _ = _data(700, 1)
    t = rf.estimators_[0].tree_
    inner = np.flatnonzero(t.children_left != -1)
    X[:50, t.feature[inner[:50]]] = t.threshold[inner[:50]].astype(np.float32)          # on a threshold
    X[50:100, t.feature[inner[:50]]] = np.nextafter(t.threshold[inner[:50]].astype(np.float32), np.float32(9))
    X[100, 3] = np.nan                                                                  # missing values
    X[101] = np.nan
    X[102] = np.float32(3e38)
    ref = rf.predict_proba(X)
    got = flat.predict_proba(X)
    np.testing.assert_array_equal(got, ref)
    assert got.dtype == np.float64 and got.shape == (700, 7)
    np.testing.assert_array_equal(flat.depth, [e.tree_.max_depth for e in rf.estimators_])
    assert not flat.wide and flat.n_nodes == sum(e.tree_.node_count for e in rf.estimators_)
    assert flat.predict_proba(X[:0]).shape == (0, 7)
    with pytest.raises(ValueError, match="expected"):
        flat.predict_proba(X[:, :5])


def test_a_forest_from_a_compact_model_file_builds_the_same_table(rf, tmp_path):
    """Its thresholds are already the float32 the table holds: the same table, slot for slot, so the
    same probabilities as the forest as trained."""
    from models.store import serialize

    path = serialize.dump(rf, tmp_path / "rf.npz")
    back = serialize.load(path)
    assert not np.array_equal(back.estimators_[0].tree_.threshold, rf.estimators_[0].tree_.threshold)
    a, b = FlatForest.from_sklearn(back), FlatForest.from_sklearn(rf)
    for field in ("table", "roots", "depth"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    X, _ = _data(500, 4)
    np.testing.assert_array_equal(a.predict_proba(X), rf.predict_proba(X))


def test_threaded_sklearn_differs_only_in_float_order(rf):
    X, _ = _data(300, 2)
    rf.n_jobs = 2
    try:
        ref = rf.predict_proba(X)
    finally:
        rf.n_jobs = 1
    np.testing.assert_allclose(FlatForest.from_sklearn(rf).predict_proba(X), ref, rtol=0, atol=1e-12)


def test_part_classifier_uses_flat_forest_and_falls_back(monkeypatch):
    rng = np.random.default_rng(3)
    means = rng.gamma(0.5, 1.0, (31, 1600))
    y = rng.integers(0, 31, 500)
    X = (means[y] + 0.5 * rng.standard_normal((500, 1600))).astype(np.float32)
    clf = PartClassifier(rf_params={"n_estimators": 10}, n_jobs=1).fit(X, y)
    p = clf.predict_proba(X[:100])
    assert isinstance(clf.__dict__.get("_flat_forest"), FlatForest)
    assert "_flat_forest" not in clf.__getstate__()          # never saved: rebuilt from the trees
    def refuse(forest):
        raise forest_mod.LeafValuesNotCounts("class_weight")

    monkeypatch.setattr(forest_mod.FlatForest, "from_sklearn", staticmethod(refuse))
    clf2 = PartClassifier(rf_params={"n_estimators": 10}, n_jobs=1).fit(X, y)
    np.testing.assert_array_equal(clf2.predict_proba(X[:100]), p)   # scikit-learn's own walk: same numbers
    assert clf2.__dict__.get("_flat_forest") is None


def test_inconsistent_node_table_is_refused(rf):
    import copy

    bad = copy.deepcopy(rf)
    t = bad.estimators_[1].tree_
    state = t.__getstate__()
    state["nodes"]["left_child"][0] = t.node_count + 5     # scikit-learn accepts this; its walk would not
    t.__setstate__(state)
    with pytest.raises(ValueError, match="inconsistent"):
        FlatForest.from_sklearn(bad)


def test_leaves_not_counts_are_refused_and_the_classifier_falls_back(rf, monkeypatch):
    """A leaf fraction that is not an integer count over the leaf weight has no exact integer entry:
    FlatForest refuses it, and PartClassifier then uses scikit-learn's walk."""
    import copy

    bad = copy.deepcopy(rf)
    t = bad.estimators_[2].tree_
    state = t.__getstate__()
    leaf = int(np.flatnonzero(state["nodes"]["left_child"] == -1)[0])
    state["values"][leaf, 0, :2] = [1 / 3 - 1e-9, 2 / 3 + 1e-9]
    t.__setstate__(state)
    with pytest.raises(forest_mod.LeafValuesNotCounts):
        FlatForest.from_sklearn(bad)
    rng = np.random.default_rng(3)
    means = rng.gamma(0.5, 1.0, (31, 1600))
    yy = rng.integers(0, 31, 300)
    XX = (means[yy] + 0.5 * rng.standard_normal((300, 1600))).astype(np.float32)
    clf = PartClassifier(rf_params={"n_estimators": 4}, n_jobs=1).fit(XX, yy)
    p = clf.predict_proba(XX[:50])

    def refuse(forest):
        raise forest_mod.LeafValuesNotCounts("test")

    clf2 = PartClassifier(rf_params={"n_estimators": 4}, n_jobs=1).fit(XX, yy)
    monkeypatch.setattr(FlatForest, "from_sklearn", staticmethod(refuse))
    assert clf2._forest() is None
    np.testing.assert_array_equal(clf2.predict_proba(XX[:50]), p)


def test_layout_left_child_is_next_slot_and_leaves_inline(rf):
    """Each tree depth first: walking the table by its own rule (left = next slot, right = + offset)
    visits scikit-learn's nodes in its preorder, and every leaf holds its integer counts inline."""
    flat = FlatForest.from_sklearn(rf)
    fmask = (1 << (flat.shift - 1)) - 1
    e16 = flat.table.view(np.uint16).reshape(-1)
    for est, root in zip(rf.estimators_[:5], flat.roots[:5], strict=True):
        t = est.tree_
        stack, slots = [(0, int(root))], []
        while stack:
            nd, s = stack.pop()
            slots.append(s)
            meta = int(flat.table[s, 1])
            if t.children_left[nd] == -1:
                assert meta >> flat.shift == 0
                counts = np.zeros(flat.n_classes)
                for e in e16[4 * s + 4: 4 * s + 4 + meta]:
                    counts[int(e) & ((1 << flat.cbits) - 1)] = int(e) >> flat.cbits
                np.testing.assert_array_equal(counts / flat.table[s, 0], t.value[nd, 0])
                continue
            assert meta & fmask == t.feature[nd]
            assert np.float32(flat.table[s:s + 1, 0].view(np.float32)[0]) <= t.threshold[nd]
            stack += [(t.children_right[nd], s + (meta >> flat.shift)), (t.children_left[nd], s + 1)]
        assert slots == sorted(slots) and len(slots) == t.node_count


def test_wide_leaf_counts_equal_sklearn():
    """Leaf counts too large for 16-bit entries (shallow trees, big leaves) take 32-bit entries."""
    rng = np.random.default_rng(4)
    X = rng.random((40000, 4), dtype=np.float32)
    y = (X[:, 0] > 0.9) + (X[:, 1] > 0.95)                  # most rows class 0: leaves of > 2**14 rows of it
    big = RandomForestClassifier(n_estimators=6, max_depth=2, random_state=0, n_jobs=1).fit(X, y)
    flat = FlatForest.from_sklearn(big)
    assert flat.wide
    Xt = rng.random((500, 4), dtype=np.float32)
    np.testing.assert_array_equal(flat.predict_proba(Xt), big.predict_proba(Xt))


def test_node_with_two_parents_is_refused(rf):
    import copy

    bad = copy.deepcopy(rf)
    t = bad.estimators_[1].tree_
    state = t.__getstate__()
    nodes = state["nodes"]
    inner = np.flatnonzero(nodes["left_child"] != -1)
    a = int(inner[1])                                       # node 1's subtree, and its right sibling:
    nodes["right_child"][0] = nodes["right_child"][a]       # the root's right child is now inside it
    t.__setstate__(state)
    with pytest.raises(ValueError, match="two parents"):
        FlatForest.from_sklearn(bad)


@pytest.mark.parametrize("field,value", [("missing_go_to_left", 255), ("threshold", np.nan),
                                         ("weighted_n_node_samples", -216.0), ("weighted_n_node_samples", 0.0)])
def test_a_table_scikit_learn_and_the_kernel_would_walk_differently_is_refused(rf, field, value):
    """Values scikit-learn accepts in a node table but on which the two walks part (or leave the table)."""
    import copy

    bad = copy.deepcopy(rf)
    t = bad.estimators_[3].tree_
    state = t.__getstate__()
    nodes = state["nodes"]
    k = 0 if field != "weighted_n_node_samples" else int(np.flatnonzero(nodes["left_child"] == -1)[0])
    nodes[field][k] = value
    t.__setstate__(state)
    with pytest.raises(ValueError, match="inconsistent"):
        FlatForest.from_sklearn(bad)


def test_negative_or_unnormalised_leaf_values_are_refused_or_left_to_sklearn(rf):
    import copy

    for values, error in (([-1.0, 2.0], ValueError), ([0.25, 0.25], forest_mod.LeafValuesNotCounts)):
        bad = copy.deepcopy(rf)
        t = bad.estimators_[0].tree_
        state = t.__getstate__()
        leaf = int(np.flatnonzero(state["nodes"]["left_child"] == -1)[0])
        state["values"][leaf, 0, :] = 0
        state["values"][leaf, 0, :2] = values
        t.__setstate__(state)
        with pytest.raises(error):
            FlatForest.from_sklearn(bad)


_BOUNDSCHECK = r'''
import dataclasses, json
import numpy as np
from sklearn.ensemble import RandomForestClassifier
from models._jit import njit
from models.estimators.forest import FlatForest

@njit
def probe(a, i):
    return a[i]

try:
    probe(np.zeros(3), 5)
    checked = False
except IndexError:
    checked = True
rng = np.random.default_rng(0)
X = rng.random((400, 12), dtype=np.float32)
y = rng.integers(0, 31, 400)                     # 31 classes: 5 class bits, so a class entry can say 31
rf = RandomForestClassifier(n_estimators=5, max_depth=6, random_state=0, n_jobs=1).fit(X, y)
flat = FlatForest.from_sklearn(rf)
shift, cb = flat.shift, flat.cbits
S = len(flat.table)
meta = flat.table[:, 1].astype(np.int64)
leaves = np.flatnonzero((meta >> shift) == 0)
inner = np.flatnonzero((meta >> shift) > 0)
r0 = int(flat.roots[0])

def forged(edit, **fields):
    t = flat.table.copy()
    edit(t)
    return dataclasses.replace(flat, table=t, **fields)

def entry(t, value):                             # the first class entry of the first leaf
    t.view(np.uint16).reshape(-1)[4 * leaves[0] + 4] = value

cases = {
    "next node past the table": forged(lambda t: t.__setitem__((r0, 1), ((S + 7) << shift) | 0)),
    "split feature past the row": forged(lambda t: t.__setitem__((r0, 1), (meta[r0] >> shift << shift)
                                                                          | ((1 << (shift - 1)) - 1))),
    "class 31 of 31 columns": forged(lambda t: entry(t, (1 << cb) | 31)),
    "leaf entries past the table": forged(lambda t: t.__setitem__((leaves[-1], 1), 10**6)),
    "leaf weight 0": forged(lambda t: t.__setitem__((leaves[0], 0), 0)),
    "root past the table": dataclasses.replace(flat, roots=flat.roots + S),
    "negative root": dataclasses.replace(flat, roots=flat.roots - S),
    "every inner node jumps past the table": forged(lambda t: t.__setitem__((inner, 1), ((S - inner) << shift))),
    "every inner node jumps to the last slot": forged(lambda t: t.__setitem__((inner, 1), ((S - 1 - inner) << shift))),
    "shift out of range": dataclasses.replace(flat, shift=40),
}
out = {"boundscheck": checked, "valid": bool(np.array_equal(flat.predict_proba(X), rf.predict_proba(X)))}
for name, ff in cases.items():
    try:
        ff.predict_proba(X)
        out[name] = "predicted"
    except Exception as exc:                     # an IndexError is an access outside an array
        ok = isinstance(exc, ValueError) and "FlatForest" in str(exc)
        out[name] = "refused" if ok else f"{type(exc).__name__} {exc}"
print(json.dumps(out))
'''


def test_the_compiled_walk_stays_in_its_tables_under_numba_boundscheck(tmp_path):
    """Tables no from_sklearn builds (every index of the walk forged) run with numba's bounds checks on, in
    a fresh process and cache: no access leaves an array (that would be an IndexError), each is refused."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = dict(os.environ, NUMBA_BOUNDSCHECK="1", NUMBA_CACHE_DIR=str(tmp_path / "numba"),
               PYTHONPATH=str(Path(__file__).resolve().parents[3]))
    r = subprocess.run([sys.executable, "-c", _BOUNDSCHECK], capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out.pop("boundscheck") is True                  # the checks really are on in that process
    assert out.pop("valid") is True
    # a jump to a slot of leaf entries reads them as a node: inside the table, so it may predict (garbage in)
    assert out.pop("every inner node jumps to the last slot") in ("refused", "predicted")
    assert out == {name: "refused" for name in out} and len(out) == 9, out


@pytest.mark.parametrize("params", [{"max_depth": 12, "min_samples_leaf": 3},       # depth first: left = next node
                                    {"max_leaf_nodes": 60},                          # best first: left stored
                                    {"max_depth": 2}])                               # big leaves: 32-bit entries
def test_a_forest_loaded_from_compact_trees_is_laid_out_from_them_without_building_its_trees(params, tmp_path):
    """The table laid out from the model file's compact arrays is the one the expanded trees give, slot for
    slot, and laying it out builds none of scikit-learn's node tables."""
    from models.store import serialize

    X, y = _data(3000 if "max_depth" in params and params["max_depth"] == 2 else 1500, 2)
    fitted = RandomForestClassifier(n_estimators=12, max_features=5, random_state=0, n_jobs=1, **params).fit(X, y)
    back = serialize.load(serialize.dump(fitted, tmp_path / "rf.npz"))
    assert all(serialize.compact_tree(e) is not None for e in back.estimators_)
    flat = FlatForest.from_sklearn(back)
    assert all(e.tree_._built is None for e in back.estimators_)
    ref = FlatForest._from_trees(fitted, int(fitted.n_features_in_), int(fitted.n_classes_))
    for field in ("table", "roots", "depth"):
        np.testing.assert_array_equal(getattr(flat, field), getattr(ref, field))
    assert (flat.shift, flat.cbits, flat.wide, flat.n_nodes) == (ref.shift, ref.cbits, ref.wide, ref.n_nodes)
    Xt, _ = _data(400, 3)
    np.testing.assert_array_equal(flat.predict_proba(Xt), fitted.predict_proba(Xt))
    np.testing.assert_array_equal(back.predict_proba(Xt), fitted.predict_proba(Xt))      # scikit-learn's walk


def test_a_part_classifier_loaded_from_a_model_file_predicts_without_building_its_trees(tmp_path):
    from models.store import serialize

    X, y = _data(1200, 5, d=1600)
    clf = PartClassifier(kind="rf", rf_params={"n_estimators": 8, "max_depth": 10}, n_jobs=1).fit(X, y)
    back = serialize.load(serialize.dump(clf, tmp_path / "parts.npz"))
    Xt, _ = _data(300, 6, d=1600)
    np.testing.assert_array_equal(back.predict_proba(Xt), clf.predict_proba(Xt))
    assert all(e.tree_._built is None for e in back.estimator_.estimators_)
