"""Model files without pickle: every estimator we save round-trips to identical predictions; hostile files
(untrusted types, object arrays, broken trees) are refused with a clear error."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from models.body.parts import N_PARTS
from models.descriptors.shape_context import DescriptorConfig
from models.store import serialize
from models.store.serialize import SerializationError


def _parts_data(n, seed):
    rng = np.random.default_rng(seed)
    means = np.random.default_rng(5).gamma(0.5, 1.0, (N_PARTS, 1600))
    y = rng.integers(0, N_PARTS, n)
    X = np.maximum(means[y] + 0.5 * rng.standard_normal((n, 1600)) - 0.3, 0)   # mostly zero, like shape contexts
    return X.astype(np.float32), y


def _roundtrip(obj, tmp_path):
    path = serialize.dump(obj, tmp_path / "m.npz")
    again = serialize.load(path)
    # same object -> same bytes (no timestamps, deterministic member order)
    assert serialize.dump(again, tmp_path / "m2.npz").read_bytes() == path.read_bytes()
    return again


@pytest.mark.parametrize("kind", ["rf", "svm"])
def test_part_classifier_roundtrip_identical(kind, tmp_path):
    from models.estimators.part_classifier import PartClassifier

    X, y = _parts_data(800, 0)
    cfg = DescriptorConfig().to_dict() if hasattr(DescriptorConfig, "to_dict") else None
    clf = PartClassifier(kind=kind, rf_params={"n_estimators": 15}, n_jobs=1, descriptor_config=cfg).fit(X, y)
    again = _roundtrip(clf, tmp_path)
    Xt, _ = _parts_data(300, 1)
    np.testing.assert_array_equal(again.predict_proba(Xt), clf.predict_proba(Xt))   # to the last bit
    assert again.get_params() == clf.get_params()
    assert again.descriptor_config_ == clf.descriptor_config_ and again.part_names_ == clf.part_names_
    if kind == "rf":
        for a, b in zip(again.estimator_.estimators_, clf.estimator_.estimators_, strict=True):
            np.testing.assert_array_equal(a.tree_.value, b.tree_.value)
            for field in ("children_left", "children_right", "feature", "impurity", "n_node_samples",
                          "weighted_n_node_samples", "missing_go_to_left"):
                np.testing.assert_array_equal(getattr(a.tree_, field), getattr(b.tree_, field), err_msg=field)
            # thresholds are stored as the largest float32 below: the same decision for every float32 input
            inner = b.tree_.children_left != -1
            np.testing.assert_array_equal(a.tree_.threshold[inner], serialize.round_down_f32(b.tree_.threshold[inner]))
        # scikit-learn's own walk over the rebuilt trees agrees too
        np.testing.assert_array_equal(again.estimator_.predict_proba(Xt), clf.estimator_.predict_proba(Xt))
        members = zipfile.ZipFile(tmp_path / "m.npz").namelist()
        assert len(members) < 30   # 15 trees share one array per node field, not 15 x 9 members


@pytest.mark.parametrize("kind", ["rvm", "linear"])
def test_orientation_roundtrip_identical(kind, tmp_path):
    from models.estimators.orientation import OrientationRegressor

    rng = np.random.default_rng(2)
    ang = np.stack([rng.normal(0, 0.1, 300), rng.normal(0, 0.1, 300), rng.uniform(-np.pi, np.pi, 300)], 1)
    X = np.abs(np.concatenate([np.sin(ang), np.cos(ang)], 1) @ rng.normal(size=(6, 400)))
    X += 0.05 * rng.standard_normal(X.shape)
    model = OrientationRegressor(kind=kind).fit(X, ang)
    again = _roundtrip(model, tmp_path)
    np.testing.assert_array_equal(again.predict(X[:50]), model.predict(X[:50]))
    if kind == "rvm":
        m, s = model.regressor_.predict(model.scaler_.transform(X[:20]), return_std=True)
        m2, s2 = again.regressor_.predict(again.scaler_.transform(X[:20]), return_std=True)
        np.testing.assert_array_equal(m, m2)
        np.testing.assert_array_equal(s, s2)
        np.testing.assert_array_equal(again.regressor_.relevance_vectors_, model.regressor_.relevance_vectors_)


def test_plain_data_roundtrip(tmp_path):
    obj = {"root_offset": [0.0, -0.01, 0.2], "bounds": None, "nan": float("nan"), "inf": -float("inf"),
           "t": (1, "a", np.float32(1.5)), "a": np.arange(100, dtype=np.int16), "s": np.array(["x", "yz"]),
           "i64": np.int64(2**40), "nested": [{"k": np.float64(0.1)}], "empty": np.zeros((0, 3))}
    again = _roundtrip(obj, tmp_path)
    assert again["root_offset"] == obj["root_offset"] and again["bounds"] is None
    assert np.isnan(again["nan"]) and again["inf"] == -np.inf
    assert again["t"] == (1, "a", 1.5) and type(again["t"][2]) is np.float32
    assert again["a"].dtype == np.int16 and np.array_equal(again["a"], obj["a"])
    assert list(again["s"]) == ["x", "yz"] and type(again["i64"]) is np.int64 and again["i64"] == 2**40
    assert again["nested"][0]["k"] == 0.1 and again["empty"].shape == (0, 3)


def _rewrite(path, out, state_fn=None, extra=None):
    """Copy an npz, editing its JSON state and/or adding members (a hostile writer)."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    state = json.loads(arrays.pop(serialize.STATE_MEMBER).tobytes())
    if state_fn:
        state_fn(state)
    with zipfile.ZipFile(out, "w") as zf:
        for k, a in {**arrays, **(extra or {})}.items():
            with zf.open(f"{k}.npy", "w") as fh:
                np.lib.format.write_array(fh, a, allow_pickle=True)
        with zf.open(f"{serialize.STATE_MEMBER}.npy", "w") as fh:
            np.lib.format.write_array(fh, np.frombuffer(json.dumps(state).encode(), np.uint8))
    return out


def test_untrusted_type_in_file_is_refused(tmp_path):
    from sklearn.preprocessing import StandardScaler

    path = serialize.dump(StandardScaler().fit(np.eye(3)), tmp_path / "s.npz")
    for name in ("os.system", "builtins.eval", "subprocess.Popen", "sklearn.pipeline.Pipeline"):
        def edit(state, name=name):
            state["root"]["$object"] = name
        bad = _rewrite(path, tmp_path / "bad.npz", edit)
        with pytest.raises(SerializationError, match="not in the trusted types"):
            serialize.load(bad)


def test_object_array_member_is_refused(tmp_path):
    path = serialize.dump({"a": np.arange(200)}, tmp_path / "s.npz")
    key = json.loads(np.load(path)[serialize.STATE_MEMBER].tobytes())["root"]["$dict"]["a"]["$array"]
    bad = _rewrite(path, tmp_path / "bad.npz", extra={key: np.array([print], dtype=object)})
    with pytest.raises(ValueError, match="allow_pickle"):
        serialize.load(bad)


@pytest.mark.parametrize("compact,member", [(False, "tree.left_child"), (True, "ctree.right")])
def test_broken_tree_is_refused_before_sklearn_sees_it(tmp_path, compact, member):
    from sklearn.ensemble import RandomForestClassifier

    X, y = _parts_data(200, 3)
    rf = RandomForestClassifier(n_estimators=2, max_depth=4, random_state=0).fit(X, y)
    path = serialize.dump(rf, tmp_path / "rf.npz", compact=compact)
    with np.load(path) as z:
        left_key = next(k for k in z.files if k.startswith(member))
        left = z[left_key].copy()
    cases = ((10**6, "out of range"), (0, "not after its parent"), (-1, "exactly one child"))
    for value, msg in cases if not compact else cases[:2]:
        bad_left = left.copy()
        bad_left[0] = value
        bad = _rewrite(path, tmp_path / "bad.npz", extra={left_key: bad_left})
        with pytest.raises(SerializationError, match=msg):
            serialize.load(bad)


def test_not_an_npz(tmp_path):
    import pickle

    (tmp_path / "p.npz").write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(SerializationError, match="looks like a pickle"):
        serialize.load(tmp_path / "p.npz")
    (tmp_path / "z.npz").write_bytes(b"PK\x03\x04garbage")
    with pytest.raises(SerializationError, match="unreadable"):
        serialize.load(tmp_path / "z.npz")


@pytest.mark.parametrize("compact,tag", [(False, "$sklearn_tree"), (True, "$sklearn_tree_compact")])
def test_inline_values_that_do_not_fit_their_dtype_and_bad_tree_sizes_are_refused(tmp_path, compact, tag):
    """numpy 1.x casts 300 into int8 as 44 with only a warning: a silently different model, so refuse it;
    a negative node count is a SerializationError naming the file, not numpy's bare ValueError."""
    from sklearn.tree import DecisionTreeClassifier

    path = serialize.dump({"a": np.arange(3, dtype=np.int8)}, tmp_path / "s.npz")
    assert serialize.load(path)["a"].tolist() == [0, 1, 2]
    for values in ([0, 1, 300], [0, 1, 2**70], [0, 1, 1.5]):
        def edit(state, values=values):
            state["root"]["$dict"]["a"]["$inline"][2] = values
        with pytest.raises(SerializationError, match=r"bad.npz: a: bad inline array"):
            serialize.load(_rewrite(path, tmp_path / "bad.npz", edit))
    X, y = _parts_data(100, 1)
    tree = serialize.dump(DecisionTreeClassifier(max_depth=3, random_state=0).fit(X, y), tmp_path / "t.npz",
                          compact=compact)
    for field, value in (("node_count", -5), ("node_count", 0), ("max_depth", -1)):
        def edit(state, field=field, value=value):
            state["root"]["state"]["$dict"]["tree_"][tag][field] = value
        with pytest.raises(SerializationError, match=r"bad.npz: DecisionTreeClassifier.tree_: tree sizes out of range"):
            serialize.load(_rewrite(tree, tmp_path / "bad.npz", edit))


def test_a_member_zip_cannot_read_is_a_serialization_error_naming_it(tmp_path):
    """An unsupported compression method (or a broken .npy header) raised NotImplementedError / a bare
    ValueError from zipfile and numpy: an internal error instead of the file's own."""
    import struct

    path = serialize.dump({"w": np.arange(100)}, tmp_path / "s.npz")
    data = bytearray(path.read_bytes())
    for sig, at in ((b"PK\x03\x04", 8), (b"PK\x01\x02", 10)):     # local and central headers: method 99
        i = data.find(sig)
        while i >= 0:
            data[i + at:i + at + 2] = struct.pack("<H", 99)
            i = data.find(sig, i + 4)
    (tmp_path / "bad.npz").write_bytes(bytes(data))
    with pytest.raises(SerializationError, match=r"bad.npz: member '__state__' unreadable \(That compression"):
        serialize.load(tmp_path / "bad.npz")
    key = json.loads(np.load(path)[serialize.STATE_MEMBER].tobytes())["root"]["$dict"]["w"]["$array"]
    with zipfile.ZipFile(path) as zin, zipfile.ZipFile(tmp_path / "hdr.npz", "w") as zout:
        for info in zin.infolist():
            blob = zin.read(info)
            zout.writestr(info, blob.replace(b"'descr'", b"'dexcr'") if info.filename == f"{key}.npy" else blob)
    with pytest.raises(SerializationError, match=rf"hdr.npz: member '{key}' unreadable"):
        serialize.load(tmp_path / "hdr.npz")


def test_a_model_file_larger_than_the_cap_uncompressed_is_refused_before_inflating(tmp_path, monkeypatch):
    """The zip directory's sizes are checked first: a small file that inflates past the cap (a deflated
    member of zeros) is one error naming the file and the member, and nothing is decoded."""
    import zipfile

    from models.store import serialize

    path = tmp_path / "bomb.npz"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("__state__.npy", b"\0" * 4_000_000)
    assert path.stat().st_size < 50_000
    monkeypatch.setattr(serialize, "MAX_MODEL_BYTES", 1_000_000)
    with pytest.raises(serialize.SerializationError, match=r"bomb\.npz: members hold 4000000 bytes .*'__state__"):
        serialize.load(path)


def test_compact_trees_load_as_lazy_trees_equal_to_the_saved_ones(tmp_path):
    """A compact tree is held as its checked arrays: its sizes and node structure without building it,
    anything else through the scikit-learn Tree it builds once; pickled it stays lazy, saved again it gives
    the same file."""
    import pickle

    from sklearn.ensemble import RandomForestClassifier
    from sklearn.tree._tree import Tree

    X, y = _parts_data(600, 3)
    rf = RandomForestClassifier(n_estimators=5, max_depth=8, random_state=0, n_jobs=1).fit(X, y)
    path = serialize.dump(rf, tmp_path / "rf.npz")
    back = serialize.load(path)
    for a, b in zip(back.estimators_, rf.estimators_, strict=True):
        lazy, want = a.tree_, b.tree_
        assert isinstance(lazy, serialize.LazyTree) and lazy._built is None
        for f in ("n_features", "n_outputs", "node_count", "max_depth", "max_n_classes", "n_leaves"):
            assert getattr(lazy, f) == getattr(want, f), f
        np.testing.assert_array_equal(lazy.n_classes, want.n_classes)
        for f in ("children_left", "children_right", "feature"):
            np.testing.assert_array_equal(getattr(lazy, f), getattr(want, f), err_msg=f)
        assert lazy._built is None
        np.testing.assert_array_equal(lazy.value, want.value)
        assert isinstance(lazy._built, Tree) and lazy.tree() is lazy._built
    Xt, _ = _parts_data(200, 4)
    again = pickle.loads(pickle.dumps(back))
    assert all(isinstance(e.tree_, serialize.LazyTree) and e.tree_._built is None for e in again.estimators_)
    np.testing.assert_array_equal(again.predict_proba(Xt), rf.predict_proba(Xt))
    with pytest.raises(AttributeError):
        getattr(serialize.LazyTree.__new__(serialize.LazyTree), "__setstate__")  # noqa: B009 (pickle probes it)
    fresh = serialize.load(path)
    assert serialize.dump(fresh, tmp_path / "again.npz").read_bytes() == path.read_bytes()
    assert all(e.tree_._built is None for e in fresh.estimators_)      # written from its arrays
    assert not hasattr(fresh.estimators_[0].tree_, "no_such_field") and fresh.estimators_[0].tree_._built is None
    full = serialize.load(serialize.dump(fresh, tmp_path / "full.npz", compact=False))
    np.testing.assert_array_equal(full.predict_proba(Xt), rf.predict_proba(Xt))
