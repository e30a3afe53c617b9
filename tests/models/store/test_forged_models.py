"""Forged model files, their card's sha256 updated to match (anyone who can write the artifacts folder can
do that): each is refused at load with one line naming the file and the field, before anything predicts.
Forests are forged in both tree encodings a model file may hold: the full node table (``hullforge-npz/1``) and
the compact one ``dump`` writes. Hypothesis mutates the stored arrays of either and the state JSON: every
mutant is refused, or loads into a model whose compiled forest walk equals scikit-learn's own and whose
probabilities are proper. Each file is loaded both ways (scikit-learn objects, and the predict-only ones the
pose runtime loads): a refusal is the same line, and a mutant that loads as the one loads as the other and
predicts the same."""

from __future__ import annotations

import copy
import json
import re
import shutil
import warnings
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from sklearn.exceptions import ConvergenceWarning

from models.body.parts import N_PARTS
from models.store import artifacts, serialize
from models.store.files import sha256_file, write_json_atomic

PC = "models.estimators.part_classifier.PartClassifier"


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A 4-tree parts_rf (compact trees; ``parts_rf_full``: the same forest as full node tables), a parts_svm,
    an orientation_linear and an orientation_rvm artifact, the part inputs and the forest's valid predictions."""
    from models.estimators.orientation import OrientationRegressor
    from models.estimators.part_classifier import PartClassifier

    root = tmp_path_factory.mktemp("genuine")
    rng = np.random.default_rng(0)
    X = rng.random((500, 1600)).astype(np.float32)
    X[X < 0.6] = 0
    y = rng.integers(0, N_PARTS, 500)
    clf = PartClassifier(rf_params={"n_estimators": 4, "max_depth": 6}, n_jobs=1).fit(X, y)
    vdir = artifacts.save(clf, "parts_rf", root)
    full = root / "parts_rf_full" / "v0001"
    shutil.copytree(vdir, full)
    serialize.dump(clf, full / "model.npz", compact=False)
    card = json.loads((full / "card.json").read_text())
    card.update(name="parts_rf", sha256=sha256_file(full / "model.npz"), model_format=serialize.FORMATS[0])
    write_json_atomic(full / "card.json", card)
    artifacts.save(PartClassifier(kind="svm", svm_params={"max_iter": 200}).fit(X[:300], y[:300]), "parts_svm", root)
    C, ang = rng.random((80, 400)), rng.uniform(-np.pi, np.pi, (80, 3))
    artifacts.save(OrientationRegressor(kind="linear").fit(C, ang), "orientation_linear", root)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)          # a few steps are enough for a fixture
        rvm = OrientationRegressor(kind="rvm", rvm_params={"max_iter": 50}).fit(C, ang)
    artifacts.save(rvm, "orientation_rvm", root)
    return root, X[:40], clf.predict_proba(X[:40])


def _read(path):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return json.loads(arrays.pop(serialize.STATE_MEMBER).tobytes()), arrays


def _write(path, state, arrays):
    arrays = {**arrays, serialize.STATE_MEMBER: np.frombuffer(json.dumps(state).encode(), np.uint8)}
    with zipfile.ZipFile(path, "w") as zf:
        for key, a in arrays.items():
            with zf.open(f"{key}.npy", "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, a, allow_pickle=False)


def _forge(base_root, out, edit=None, card_edit=None, name="parts_rf", source=None):
    """Copy artifact ``source`` (default ``name``) v0001 to ``out/name/v0001``, apply ``edit(state, arrays)``
    to its model file and ``card_edit(card)`` to its card, with the card's sha256 updated."""
    vdir = out / name / "v0001"
    shutil.copytree(base_root / (source or name) / "v0001", vdir)
    model = vdir / "model.npz"
    if edit is not None:
        state, arrays = _read(model)
        edit(state, arrays)
        _write(model, state, arrays)
    card = json.loads((vdir / "card.json").read_text())
    card.update(name=name, sha256=sha256_file(model))
    if card_edit is not None:
        card_edit(card)
    write_json_atomic(vdir / "card.json", card)
    return vdir


def _root(state):
    return state["root"]["state"]["$dict"]


def _forest(state):
    return _root(state)["estimator_"]["state"]["$dict"]


def _trees(state):
    """Each tree's description, in either encoding."""
    return [next(v for k, v in t["state"]["$dict"]["tree_"].items() if k.startswith("$sklearn_tree"))
            for t in _forest(state)["estimators_"]]


def _col(arrays, ref):
    """The rows ``ref`` (a slice reference) of their member, as a writable view."""
    return arrays[ref[0]][ref[1]:ref[2]]


def _set(field, node, value, tree=0):
    def edit(state, arrays):
        _col(arrays, _trees(state)[tree]["nodes"][field])[node] = value
    return edit


def _every_tree(**spec):
    def edit(state, arrays):
        for t in _trees(state):
            t.update(spec)
    return edit


def _chain(*edits):
    def edit(state, arrays):
        for e in edits:
            e(state, arrays)
    return edit


def _root_set(**values):
    def edit(state, arrays):
        _root(state).update(values)
    return edit


def _inner(state, arrays, field, value):
    t = _trees(state)[0]
    left = _col(arrays, t["nodes"]["left_child"])
    _col(arrays, t["nodes"][field])[left != -1] = value


def _leaf_values(value):
    def edit(state, arrays):
        t = _trees(state)[0]
        leaf = int(np.flatnonzero(_col(arrays, t["nodes"]["left_child"]) == -1)[0])
        _col(arrays, t["values"])[leaf] = value
    return edit


def _member(field, convert):
    def edit(state, arrays):
        key = _trees(state)[0]["nodes"][field][0]
        arrays[key] = convert(arrays[key])
    return edit


def _structured(a):
    b = np.zeros(len(a), dtype=[("x", "<f8")])
    b["x"] = a
    return b


def _tree_classes_31(state, arrays):
    _forest(state)["classes_"] = {"$inline": ["<i8", [N_PARTS], list(range(1, N_PARTS + 1)), False]}


def _non_tree(state, arrays):
    _forest(state)["estimators_"][0] = {"$object": "sklearn.preprocessing.StandardScaler",
                                        "state": {"$dict": {"with_mean": True, "with_std": True, "copy": True}}}


def _two_parents(state, arrays):
    t = _trees(state)[0]
    left, right = _col(arrays, t["nodes"]["left_child"]), _col(arrays, t["nodes"]["right_child"])
    a = int(np.flatnonzero(left != -1)[1])                  # an inner node under the root's left child
    right[0] = right[a]


SEGV = _chain(_root_set(kind="svm"), _every_tree(n_features=10**9), _set("feature", 0, 10**8))

#: (id, edit of the model file, what the one-line error must name)
MODEL_CASES = [
    ("kind svm, n_features 1e9, root split on feature 1e8 (a segfault)", SEGV,
     r"estimators_\[0\]\.n_features_in_: 1600, its tree_ has 1000000000"),
    ("kind svm, n_features 1e9, root split on feature 1999 (read past the row)",
     _chain(_root_set(kind="svm"), _every_tree(n_features=10**9), _set("feature", 0, 1999)),
     r"estimators_\[0\]\.n_features_in_"),
    ("root split on feature 1999", _set("feature", 0, 1999),
     r"tree_: node 0: split feature 1999 out of range 0\.\.1599"),
    ("every tree 2000 features, root split on 1999", _chain(_every_tree(n_features=2000), _set("feature", 0, 1999)),
     r"n_features_in_: 1600, its tree_ has 2000"),
    ("missing_go_to_left 255", _set("missing_go_to_left", 0, 255),
     r"tree_: node 0: missing_go_to_left 255, expected 0 or 1"),
    ("negative weighted_n_node_samples", _set("weighted_n_node_samples", 0, -216.0),
     r"node 0: weighted_n_node_samples"),
    ("NaN thresholds", lambda s, a: _inner(s, a, "threshold", np.nan), r"node 0: threshold nan"),
    ("infinite threshold", _set("threshold", 0, np.inf), r"node 0: threshold inf"),
    ("all-zero leaf values", _leaf_values(0.0), r"leaf class fractions sum to \[0\.0\], expected 1"),
    ("leaf values not summing to 1", _leaf_values(0.5), r"leaf class fractions sum to"),
    ("negative leaf value", _leaf_values(-1.0), r"values not finite and >= 0"),
    ("infinite leaf value", _leaf_values(np.inf), r"values not finite and >= 0"),
    ("structured dtype", _member("threshold", _structured),
     r"array 'tree\.threshold\.\d+' has dtype \[\('x', '<f8'\)\]"),
    ("big-endian dtype", _member("threshold", lambda a: a.astype(">f8")), r"has dtype >f8, expected a native-endian"),
    ("float feature column", _member("feature", lambda a: a.astype(np.float64)), r"tree field 'feature'"),
    ("a non-tree estimator", _non_tree, r"estimators_\[0\]: expected a DecisionTreeClassifier, got StandardScaler"),
    ("injected _flat_forest", _root_set(_flat_forest={"$dict": {"table": [1, 2, 3]}}),
     r"PartClassifier\._flat_forest: private attribute"),
    ("a method shadowed", _root_set(predict_proba=1), r"PartClassifier\.predict_proba: would shadow"),
    ("classes_ containing 31", _tree_classes_31, r"PartClassifier\.estimator_\.classes_: expected increasing part "
                                                 r"indices in 0\.\.30"),
    ("descriptor_config an int", _root_set(descriptor_config=7),
     r"PartClassifier\.descriptor_config: expected None or a dict or a DescriptorConfig, got int 7"),
    ("descriptor_config a list", _root_set(descriptor_config=[1, 2]), r"PartClassifier\.descriptor_config: expected"),
    ("descriptor_config of another width", _root_set(descriptor_config={"$dict": {"sc_radial": 5}}),
     r"PartClassifier\.descriptor_config: sc_radial 5 \(fitted: 10\) differs"),
    ("kind svm holding trees", _root_set(kind="svm"), r"PartClassifier\.estimator_: kind 'svm' holds a "
                                                      r"OneVsRestCalibratedSVM, got a RandomForestClassifier"),
    ("unknown kind", _root_set(kind="knn"), r"PartClassifier\.kind: 'knn'"),
    ("n_features_in_ 2000", _root_set(n_features_in_=2000), r"PartClassifier\.n_features_in_: 2000"),
    ("part names changed", _root_set(part_names_={"$tuple": ["head"]}), r"PartClassifier\.part_names_"),
    ("child index out of range", _set("right_child", 0, 10**6), r"node 0: child index out of range"),
    ("child before its parent", _set("left_child", 0, 0), r"node 0: child index not after its parent"),
    ("a node with two parents", _two_parents, r"2 parents for node"),
    ("max_depth below the tree's depth", _every_tree(max_depth=1), r"tree max_depth 1, but its deepest leaf"),
    ("node_count 1e10 (allocated before the rows were checked)", _every_tree(node_count=10**10),
     r"tree field 'left_child': expected 10000000000 rows"),
    ("n_classes 30 against 31-class values", _every_tree(n_classes=[30]), r"tree values: expected \(\d+, 1, 30\)"),
    ("forest n_jobs a string", lambda s, a: _forest(s).update(n_jobs="many"), r"estimator_\.n_jobs: expected an "
                                                                              r"integer"),
]


def _refused(root, name, field):
    """The one-line refusal of both loads (scikit-learn objects, predict-only ones): the same line."""
    vdir = root / name / "v0001"
    with pytest.raises(artifacts.ArtifactFormatError) as err:
        artifacts.load(name, root=root)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(str(vdir)), msg
    assert re.search(field, msg), msg
    with pytest.raises(artifacts.ArtifactFormatError) as err:
        artifacts.load(name, root=root, runtime=True)
    assert str(err.value) == msg
    return msg


def _cset(field, index, value, tree=0):
    """Element ``index`` of a compact tree's stored ``field`` (inner-node fields: the index-th inner node)."""
    def edit(state, arrays):
        _col(arrays, _trees(state)[tree][field])[index] = value
    return edit


def _cmember(field, convert):
    def edit(state, arrays):
        ref = _trees(state)[0][field]
        arrays[ref[0]] = convert(arrays[ref[0]])
    return edit


def _cpop(field):
    def edit(state, arrays):
        _trees(state)[0].pop(field)
    return edit


def _duplicate_class(state, arrays):
    t = _trees(state)[0]
    per_leaf = _col(arrays, t["leaf_n"]).astype(int)
    k = int(np.flatnonzero(per_leaf >= 2)[0])              # a leaf of two classes or more: its first two equal
    first = int(per_leaf[:k].sum())
    cls = _col(arrays, t["leaf_class"])
    cls[first + 1] = cls[first]


def _stored_impurity(value):
    def edit(state, arrays):
        t = _trees(state)[0]
        arrays["imp"] = np.full(t["node_count"], value)
        t["impurity"] = ["imp", 0, t["node_count"]]
    return edit


def _compact_two_parents(state, arrays):
    right = _col(arrays, _trees(state)[0]["right"])
    right[0] = right[1]                                   # the root's right child is its left child's too


#: (id, edit of a model file of compact trees, what the one-line error must name)
COMPACT_CASES = [
    ("kind svm, n_features 1e9, root split on feature 65535",
     _chain(_root_set(kind="svm"), _every_tree(n_features=10**9), _cset("feature", 0, 65535)),
     r"estimators_\[0\]\.n_features_in_: 1600, its tree_ has 1000000000"),
    ("root split on feature 1999", _cset("feature", 0, 1999), r"tree_: node 0: split feature 1999 out of range"),
    ("missing_go_to_left bits past the 75 nodes", _cset("missing_go_to_left", -1, 255),
     r"tree_: compact field 'missing_go_to_left': bits set past the 75 nodes"),
    ("NaN threshold", _cset("threshold", 0, np.nan), r"tree_: node 0: threshold nan"),
    ("infinite threshold", _cset("threshold", 0, -np.inf), r"tree_: node 0: threshold -inf"),
    ("right child out of range", _cset("right", 0, 10**6), r"node 0: child index out of range"),
    ("right child the root itself", _cset("right", 0, 0), r"node 0: child index not after its parent"),
    ("explicit left child before its parent", _chain(
        lambda s, a: a.update(lft=np.zeros(_col(a, _trees(s)[0]["right"]).shape, np.int32)),
        lambda s, a: _trees(s)[0].update(left=["lft", 0, len(a["lft"])])), r"node 0: child index not after"),
    ("a node with two parents", _compact_two_parents, r"2 parents for node"),
    ("every leaf bit set, past the 75 nodes too", _cmember("leaf", lambda a: np.full_like(a, 255)),
     r"tree_: compact field 'leaf': bits set past the 75 nodes"),
    ("every node a leaf", _cmember("leaf", lambda a: np.packbits(np.ones(75, bool))),
     r"tree_: compact tree field 'right': expected 0 rows"),
    ("no node a leaf", _cmember("leaf", np.zeros_like), r"compact tree field 'right': expected \d+ rows"),
    ("a leaf without classes", _cset("leaf_n", 0, 0), r"compact tree field 'leaf_class': expected \d+ rows"),
    ("a class count 0", _cset("leaf_count", 0, 0), r"compact leaves: a leaf without classes, a class count 0"),
    ("a leaf without samples", _cset("leaf_samples", 0, 0), r"compact leaves: .* or no samples"),
    ("class 31", _cset("leaf_class", 0, 31), r"compact field 'leaf_class': expected classes ascending in 0\.\.30"),
    ("a class twice in one leaf", _duplicate_class, r"compact field 'leaf_class': expected classes ascending"),
    ("NaN stored impurity", _stored_impurity(np.nan), r"compact field 'impurity': expected finite numbers"),
    ("float64 thresholds", _cmember("threshold", lambda a: a.astype(np.float64)),
     r"compact tree field 'threshold': expected \d+ rows of <f4, got \(\d+,\) of float64"),
    ("int64 features", _cmember("feature", lambda a: a.astype(np.int64)), r"compact tree field 'feature'"),
    ("big-endian features", _cmember("feature", lambda a: a.astype(">u2")), r"has dtype >u2, expected a native-endian"),
    ("no right children", _cpop("right"), r"compact tree description incomplete \(no 'right'\)"),
    ("an unknown field", lambda s, a: _trees(s)[0].update(extra=1), r"compact tree fields \['extra'\] unknown"),
    ("two outputs", _every_tree(n_outputs=2), r"tree sizes out of range: n_outputs: 2 out of range 1\.\.1"),
    ("max_depth below the tree's depth", _every_tree(max_depth=1), r"tree max_depth 1, but its deepest leaf"),
    ("node_count 1e10 (allocated before the rows were checked)", _every_tree(node_count=10**10),
     r"compact tree field 'leaf': expected 1250000000 rows"),
    ("n_classes 30 against class 30", _every_tree(n_classes=[30]),
     r"tree_: compact field 'leaf_class': expected classes ascending in 0\.\.29 per leaf"),
    ("a compact tree in a hullforge-npz/1 file", lambda s, a: s.update(format=serialize.FORMATS[0]),
     r"unknown JSON node \['\$sklearn_tree_compact'\]"),
]


@pytest.mark.parametrize("edit,field", [c[1:] for c in MODEL_CASES], ids=[c[0] for c in MODEL_CASES])
def test_a_forged_part_model_is_refused_at_load_naming_file_and_field(base, tmp_path, edit, field):
    """Full node tables (``hullforge-npz/1``, still loaded)."""
    root, _, _ = base
    _forge(root, tmp_path, edit, source="parts_rf_full")
    assert _refused(tmp_path, "parts_rf", field).startswith(str(tmp_path / "parts_rf" / "v0001" / "model.npz"))


@pytest.mark.parametrize("edit,field", [c[1:] for c in COMPACT_CASES], ids=[c[0] for c in COMPACT_CASES])
def test_a_forged_compact_forest_is_refused_at_load_naming_file_and_field(base, tmp_path, edit, field):
    root, _, _ = base
    _forge(root, tmp_path, edit)
    assert _refused(tmp_path, "parts_rf", field).startswith(str(tmp_path / "parts_rf" / "v0001" / "model.npz"))


def test_the_genuine_models_load_and_predict_as_saved(base, tmp_path):
    root, X, p = base
    _forge(root, tmp_path, lambda s, a: None)          # rewritten by the forger's own writer: still the same model
    _forge(root, tmp_path / "full", lambda s, a: None, source="parts_rf_full")
    for r in (root, tmp_path, tmp_path / "full"):
        model, card = artifacts.load("parts_rf", root=r)
        assert card["model_format"] == (serialize.FORMATS[0] if r.name == "full" else serialize.FORMAT)
        np.testing.assert_array_equal(model.predict_proba(X), p)
    orient, _ = artifacts.load("orientation_linear", root=root)
    assert orient.predict(np.zeros((2, 400))).shape == (2, 3)


CARD_CASES = [
    ("empty model_class", "parts_rf", None, lambda c: c.update(model_class=""),
     r"card\.json: field 'model_class' is '', expected the dotted class"),
    ("no model_class", "parts_rf", None, lambda c: c.pop("model_class"), r"card\.json: field 'model_class' is None"),
    ("an orientation model as parts_rf, model_class empty", "parts_rf", "orientation_linear",
     lambda c: c.update(model_class=""), r"field 'model_class' is ''"),
    ("an orientation model as parts_rf", "parts_rf", "orientation_linear", None,
     r"model\.npz: holds a models\.estimators\.orientation\.OrientationRegressor; an artifact named 'parts_rf' must "
     r"hold a models\.estimators\.part_classifier\.PartClassifier"),
    ("a part model as orientation_rvm", "orientation_rvm", "parts_rf", None, r"an artifact named 'orientation_rvm'"),
    ("a forest as parts_svm", "parts_svm", "parts_rf", None,
     r"model\.npz: field 'kind' is 'rf'; an artifact named 'parts_svm' holds kind 'svm'"),
    ("a linear orientation model as orientation_rvm", "orientation_rvm", "orientation_linear", None,
     r"field 'kind' is 'linear'"),
    ("card params.kind differs", "parts_rf", None, lambda c: c["params"].update(kind="svm"),
     r"card\.json: field 'params\.kind' is 'svm'"),
    ("card names another class", "parts_rf", None, lambda c: c.update(model_class="sklearn.linear_model.Ridge"),
     r"holds a models\.estimators\.part_classifier\.PartClassifier, its card says"),
    ("a part model as pose_runtime", "pose_runtime", "parts_rf", None, r"must hold a builtins\.dict"),
]


@pytest.mark.parametrize("name,source,card_edit,field", [c[1:] for c in CARD_CASES], ids=[c[0] for c in CARD_CASES])
def test_a_model_under_another_name_or_card_is_refused(base, tmp_path, name, source, card_edit, field):
    _forge(base[0], tmp_path, None, card_edit, name=name, source=source)
    _refused(tmp_path, name, field)


def _orient(edit):
    def wrapped(state, arrays):
        edit(state["root"]["state"]["$dict"], arrays)
    return wrapped


ORIENT_CASES = [
    ("kind rvm holding a ridge", _orient(lambda s, a: s.update(kind="rvm")), r"regressor_: kind 'rvm' holds a RVR"),
    ("a scaler of another width", _orient(lambda s, a: s["scaler_"]["state"]["$dict"].update(n_features_in_=399)),
     r"OrientationRegressor\.scaler_\.mean_: shape \(400,\), expected \(399,\)"),
    ("angular bins not dividing the descriptor", _orient(lambda s, a: s.update(angular_bins=7)),
     r"angular_bins: 7 does not divide"),
    ("a PCA instead of the scaler", _orient(lambda s, a: s.update(scaler_=s["pca_"])),
     r"OrientationRegressor\.scaler_: expected a StandardScaler, got PCA"),
    ("a tiny scale (inf predictions)", _orient(lambda s, a: _scale(s["scaler_"], a, 1e-320)),
     r"OrientationRegressor\.regressor_: with scaler_ and pca_, predictions .* would overflow"),
]


def _scale(scaler, arrays, value):
    """Set the first entry of a scaler's ``scale_`` (stored as a member)."""
    arrays[scaler["state"]["$dict"]["scale_"]["$array"]][0] = value


def test_a_forged_svm_whose_decisions_overflow_is_refused(base, tmp_path):
    _forge(base[0], tmp_path, lambda s, a: _scale(_root(s)["scaler_"], a, 1e-300), name="parts_svm")
    _refused(tmp_path, "parts_svm", r"PartClassifier\.estimator_\.coef_: with scaler_\.scale_ and calibration_, "
                                    r"decisions on shape contexts .* would overflow")


@pytest.mark.parametrize("edit,field", [c[1:] for c in ORIENT_CASES], ids=[c[0] for c in ORIENT_CASES])
def test_a_forged_orientation_model_is_refused(base, tmp_path, edit, field):
    _forge(base[0], tmp_path, edit, name="orientation_linear")
    _refused(tmp_path, "orientation_linear", field)


# --------------------------------------------------------------------------------------- hypothesis

_EDGE_INTS = [-2**63, -2**31, -1, 0, 1, 2, 5, 30, 31, 32, 255, 1599, 1600, 1999, 2**31 - 1, 2**40]
_VALUES = st.one_of(st.sampled_from(_EDGE_INTS), st.integers(-2**62, 2**62),
                    st.floats(allow_nan=True, allow_infinity=True, width=64))


@pytest.fixture(scope="module", params=["compact", "full"])
def genuine_file(base, tmp_path_factory, request):
    """The genuine model file's state and arrays (compact trees, or full node tables), and a root holding a
    copy of its version to forge."""
    root = tmp_path_factory.mktemp("mutants")
    vdir = _forge(base[0], root, source="parts_rf" if request.param == "compact" else "parts_rf_full")
    state, arrays = _read(vdir / "model.npz")
    return state, arrays, vdir


def _check_mutant(vdir, state, arrays, X):
    """Refused at load with one line naming the file, or a model whose two walks agree on proper
    probabilities."""
    path = vdir / "model.npz"
    _write(path, state, arrays)
    card = json.loads((vdir / "card.json").read_text())
    write_json_atomic(vdir / "card.json", {**card, "sha256": sha256_file(path)})
    light = _load_predict_only("parts_rf", vdir)
    try:
        model, _ = artifacts.load("parts_rf", root=vdir.parent.parent)
    except artifacts.ArtifactFormatError as exc:
        assert "\n" not in str(exc) and str(exc).startswith(str(vdir)), str(exc)
        event("refused")
        if light is not None:            # what only scikit-learn reads (a parameter, a method's name) was forged
            event("refused, predict-only loaded")
            p = light.predict_proba(X)
            assert p.shape == (len(X), N_PARTS) and np.isfinite(p).all()
            np.testing.assert_allclose(p.sum(axis=1), 1.0, rtol=0, atol=1e-12)
        return False
    event("loaded")
    p = model.predict_proba(X)
    assert p.shape == (len(X), N_PARTS) and np.isfinite(p).all()
    np.testing.assert_allclose(p.sum(axis=1), 1.0, rtol=0, atol=1e-12)
    sk = model.estimator_.predict_proba(X)                  # scikit-learn's own walk over the same trees
    cls = np.asarray(model.estimator_.classes_).astype(np.int64)
    np.testing.assert_array_equal(p[:, cls], sk / sk.sum(axis=1, keepdims=True))
    assert light is not None, "loaded as scikit-learn objects, refused as predict-only ones"
    np.testing.assert_array_equal(light.predict_proba(X), p)
    return True


def _load_predict_only(name, vdir):
    """The predict-only model of a mutant, or None when that load refuses it (one line naming the file)."""
    try:
        return artifacts.load(name, root=vdir.parent.parent, runtime=True)[0]
    except artifacts.ArtifactFormatError as exc:
        assert "\n" not in str(exc) and str(exc).startswith(str(vdir)), str(exc)
        return None


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_node_table_mutations_are_refused_or_predict_like_sklearn(base, genuine_file, data):
    from sklearn.tree._tree import NODE_DTYPE

    state, arrays, out = genuine_file
    X = base[1]
    state, arrays = copy.deepcopy(state), {k: v.copy() for k, v in arrays.items()}
    trees = _trees(state)
    for _ in range(data.draw(st.integers(1, 3), label="mutations")):
        t = trees[data.draw(st.integers(0, len(trees) - 1), label="tree")]
        if "nodes" in t:
            field = data.draw(st.sampled_from([*NODE_DTYPE.names, "values"]), label="field")
            col = _col(arrays, t["values"] if field == "values" else t["nodes"][field])
        else:                                                   # every array the compact encoding stores
            field = data.draw(st.sampled_from(sorted(k for k, v in t.items() if isinstance(v, list)
                                                     and k != "n_classes")), label="field")
            col = _col(arrays, t[field])
        node = data.draw(st.integers(0, len(col) - 1), label="node")
        value = data.draw(_VALUES, label="value")
        with np.errstate(all="ignore"):
            try:
                col[node] = np.asarray(value).astype(col.dtype)
            except (OverflowError, ValueError):                # a NaN into an integer column: use the edge ints
                col[node] = data.draw(st.sampled_from(_EDGE_INTS[2:11]), label="int value")
    _check_mutant(out, state, arrays, X)


def _paths(node, at=()):
    """Every path into the JSON state (dict keys and list indices)."""
    yield at
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, (*at, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, (*at, i))


_JSON = st.recursive(st.none() | st.booleans() | st.sampled_from(_EDGE_INTS) | st.floats(width=64)
                     | st.text(max_size=6) | st.sampled_from(["$array", "$inline", "$object", "rf", "svm", "a0"]),
                     lambda c: st.lists(c, max_size=3) | st.dictionaries(
                         st.sampled_from(["$array", "$dict", "$tuple", "$object", "state", "$inline", "x"]), c,
                         max_size=2),
                     max_leaves=6)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_state_json_mutations_are_refused_or_predict_like_sklearn(base, genuine_file, data):
    state, arrays, out = genuine_file
    paths = [p for p in _paths(state) if p]
    state = copy.deepcopy(state)
    for _ in range(data.draw(st.integers(1, 2), label="mutations")):
        path = data.draw(st.sampled_from(paths), label="path")
        node = state
        try:
            for k in path[:-1]:
                node = node[k]
            node[path[-1]] = data.draw(_JSON, label="value")
        except (KeyError, IndexError, TypeError):              # an earlier mutation removed the path
            continue
    _check_mutant(out, state, arrays, base[1])


@pytest.fixture(scope="module")
def other_files(base, tmp_path_factory):
    """Per artifact: the genuine state and arrays and a root holding a copy of the version to forge."""
    root = tmp_path_factory.mktemp("other_mutants")
    out = {}
    for name in ("parts_svm", "orientation_linear", "orientation_rvm"):
        vdir = _forge(base[0], root, name=name)
        out[name] = (*_read(vdir / "model.npz"), vdir)
    return out


@pytest.mark.parametrize("name", ["parts_svm", "orientation_linear", "orientation_rvm"])
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_svm_and_orientation_mutations_are_refused_or_predict_finite_numbers(base, other_files, name, data):
    """Array elements and state JSON values of the other estimators mutated: refused at load, or a model
    that predicts finite numbers of the right shape (probabilities summing to 1)."""
    state, arrays, vdir = other_files[name]
    state, arrays = copy.deepcopy(state), {k: v.copy() for k, v in arrays.items()}
    if data.draw(st.booleans(), label="arrays"):
        numeric = sorted(k for k, a in arrays.items() if a.size and a.dtype.kind in "biuf")
        key = data.draw(st.sampled_from(numeric), label="member")
        flat = arrays[key].reshape(-1)
        k = data.draw(st.integers(0, flat.size - 1), label="element")
        with np.errstate(all="ignore"):
            try:
                flat[k] = np.asarray(data.draw(_VALUES, label="value")).astype(flat.dtype)
            except (OverflowError, ValueError):
                flat[k] = 0
    else:
        paths = [p for p in _paths(state) if p]
        path = data.draw(st.sampled_from(paths), label="path")
        node = state
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = data.draw(_JSON, label="value")
    path = vdir / "model.npz"
    _write(path, state, arrays)
    card = json.loads((vdir / "card.json").read_text())
    write_json_atomic(vdir / "card.json", {**card, "sha256": sha256_file(path)})
    light = _load_predict_only(name, vdir)
    try:
        model, _ = artifacts.load(name, root=vdir.parent.parent)
    except artifacts.ArtifactFormatError as exc:
        assert "\n" not in str(exc) and str(exc).startswith(str(vdir)), str(exc)
        event("refused")
        return
    event("loaded")
    assert light is not None, "loaded as scikit-learn objects, refused as predict-only ones"
    if name == "parts_svm":
        p = model.predict_proba(base[1])
        assert p.shape == (len(base[1]), N_PARTS) and np.isfinite(p).all()
        np.testing.assert_allclose(p.sum(axis=1), 1.0, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(light.predict_proba(base[1]), p)
    else:
        C = np.random.default_rng(1).random((5, 400))
        a = model.predict(C)
        assert a.shape == (5, 3) and np.isfinite(a).all()
        np.testing.assert_array_equal(light.predict(C), a)


@pytest.mark.slow
def test_the_segfault_model_is_a_one_line_error_of_hullforge_evaluate(tiny_trained, tmp_path):
    """The forged parts_rf that killed ``hullforge evaluate`` with SIGSEGV (kind "svm", every tree 10^9
    features, the root split on feature 10^8), in a real process: exit 2 and one error line."""
    import os
    import subprocess
    import sys

    from tests.conftest import copy_artifacts

    root = copy_artifacts(tiny_trained, tmp_path / "artifacts")
    latest = sorted((root / "parts_rf").glob("v*"))[-1]
    shutil.move(latest, tmp_path / "genuine" / "parts_rf" / "v0001")
    genuine = tmp_path / "genuine" / "parts_rf" / "v0001" / "model.npz"     # as full node tables, SEGV's fields
    serialize.dump(serialize.load(genuine), genuine, compact=False)
    _forge(tmp_path / "genuine", root, SEGV,
           card_edit=lambda c: c.update(version=latest.name, model_format=serialize.FORMATS[0]))
    shutil.move(root / "parts_rf" / "v0001", latest)
    env = dict(os.environ, HULLFORGE_ARTIFACTS=str(root))
    r = subprocess.run([sys.executable, "-m", "hullforge", "evaluate", "--dataset", str(tiny_trained.dataset),
                        "--artifacts", str(root), "--report", str(tmp_path / "report"), "--max-turn", "0"],
                       capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = [line for line in r.stderr.splitlines() if line.startswith("hullforge: error:")]
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert f"{latest / 'model.npz'}: PartClassifier.estimator_.estimators_[0].n_features_in_" in lines[0]
