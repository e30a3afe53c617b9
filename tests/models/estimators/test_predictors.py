"""The predict-only models (``models.estimators.predictors``, what ``runtime=True`` loads) predict bit for bit
what the scikit-learn objects of the same model file predict: each scikit-learn piece alone, every model kind
fitted here, the tiny dataset's trained models and the trained default artifacts."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from sklearn.decomposition import PCA
from sklearn.exceptions import ConvergenceWarning
from sklearn.linear_model import Ridge
from sklearn.metrics.pairwise import linear_kernel, rbf_kernel
from sklearn.preprocessing import StandardScaler

from models.body.parts import N_PARTS
from models.estimators import predictors
from models.estimators.orientation import OrientationRegressor
from models.estimators.part_classifier import PartClassifier
from models.estimators.rvm import RVR
from models.store import artifacts, serialize
from tests import shared_paths

DEFAULT_ROOT = shared_paths.REPO / "artifacts"
LEGACY = shared_paths.VENDORED / "legacy_artifacts"


def _both(obj, path):
    """(scikit-learn, predict-only) objects of ``obj`` dumped to ``path``."""
    serialize.dump(obj, path)
    return serialize.load(path), serialize.load(path, runtime=True)


def _shape_contexts(rng, n, d=1600, dtype=np.float32):
    X = rng.random((n, d)) * (rng.random((n, d)) < 0.1)
    return (X / np.maximum(X.sum(axis=1, keepdims=True), 1e-12)).astype(dtype)


def _descriptors(rng, n, d=400):
    X = rng.random((n, d))
    return X / X.sum(axis=1, keepdims=True)


def test_kernels_equal_scikit_learns_including_the_zero_diagonal():
    rng = np.random.default_rng(0)
    X, Y = rng.normal(size=(60, 7)), rng.normal(size=(25, 7))
    for a, b in ((X, Y), (X, X)):
        assert np.array_equal(predictors.rbf_kernel(a, b, 0.3), rbf_kernel(a, b, gamma=0.3))
        assert np.array_equal(predictors.linear_kernel(a, b), linear_kernel(a, b))
    assert (np.diag(predictors.rbf_kernel(X, X, 0.3)) == 1.0).all()


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("with_mean", [True, False])
def test_scaler_transform_equals_scikit_learns_in_the_input_dtype(tmp_path, dtype, with_mean):
    rng = np.random.default_rng(1)
    X = rng.normal(3.0, 2.0, (200, 9)).astype(dtype)
    full, light = _both(StandardScaler(with_mean=with_mean).fit(X), tmp_path / "s.npz")
    assert type(light) is predictors.Scaler
    Z = rng.normal(3.0, 2.0, (50, 9)).astype(dtype)
    got, want = light.transform(Z), full.transform(Z)
    assert got.dtype == want.dtype == dtype and np.array_equal(got, want)
    assert np.array_equal(Z, Z.copy()) and got is not Z                # the input is left as it was


@pytest.mark.parametrize("whiten", [False, True])
def test_pca_inverse_transform_equals_scikit_learns(tmp_path, whiten):
    rng = np.random.default_rng(2)
    full, light = _both(PCA(n_components=3, whiten=whiten).fit(rng.normal(size=(100, 6))), tmp_path / "p.npz")
    Z = rng.normal(size=(40, 3))
    assert np.array_equal(light.inverse_transform(Z), full.inverse_transform(Z))


@pytest.mark.parametrize("outputs", [1, 3])
def test_ridge_predict_equals_scikit_learns(tmp_path, outputs):
    rng = np.random.default_rng(3)
    X = rng.normal(size=(80, 12))
    y = rng.normal(size=(80, outputs))[:, 0] if outputs == 1 else rng.normal(size=(80, outputs))
    full, light = _both(Ridge(alpha=0.5).fit(X, y), tmp_path / "r.npz")
    Z = rng.normal(size=(30, 12))
    got = light.predict(Z)
    assert got.shape == full.predict(Z).shape and np.array_equal(got, full.predict(Z))


@pytest.mark.parametrize("kernel,outputs", [("rbf", 3), ("rbf", 1), ("linear", 2)])
def test_rvr_mean_and_std_equal_the_fitted_estimators(tmp_path, kernel, outputs):
    rng = np.random.default_rng(4)
    X = rng.normal(size=(120, 5))
    y = np.column_stack([np.sin(X[:, 0] + k) for k in range(outputs)])
    y = y[:, 0] if outputs == 1 else y
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        rvr = RVR(kernel=kernel, max_iter=200).fit(X, y)
    full, light = _both(rvr, tmp_path / "v.npz")
    assert type(light) is predictors.RVRModel and isinstance(rvr, predictors.RVRModel)
    Z = rng.normal(size=(40, 5))
    for a, b in ((light.predict(Z), rvr.predict(Z)), (light.predict(Z, return_std=True), full.predict(Z, True))):
        for u, v in zip(np.atleast_1d(a) if isinstance(a, tuple) else (a,), b if isinstance(b, tuple) else (b,),
                        strict=True):
            assert np.array_equal(u, v)


def _orientation_models():
    rng = np.random.default_rng(5)
    C, ang = _descriptors(rng, 90), rng.uniform(-np.pi, np.pi, (90, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        yield "linear", OrientationRegressor(kind="linear").fit(C, ang)
        yield "linear rolls", OrientationRegressor(kind="linear", angular_bins=8).fit(C, ang)
        yield "rvm", OrientationRegressor(kind="rvm", rvm_params={"max_iter": 60}).fit(C, ang)
        yield "canonical rvm", OrientationRegressor(kind="rvm", angular_bins=8,
                                                    rvm_params={"max_iter": 60}).fit(C, ang)


@pytest.mark.parametrize("label,model", list(_orientation_models()), ids=lambda v: v if isinstance(v, str) else "")
def test_orientation_predictions_equal_the_fitted_regressors(tmp_path, label, model):
    full, light = _both(model, tmp_path / "o.npz")
    assert type(light) is predictors.OrientationModel and type(light.scaler_) is predictors.Scaler
    X = _descriptors(np.random.default_rng(6), 25)
    assert np.array_equal(light.predict(X), full.predict(X))
    assert np.array_equal(light.predict(X[0]), full.predict(X[0]))     # one descriptor, as the runtime passes it
    np.testing.assert_allclose(light.predict(X), model.predict(X), rtol=0, atol=1e-12)   # (arrays' memory order)


def _not_counts(clf):
    """``clf`` with one leaf of its third tree holding fractions that are no integer counts over its weight."""
    t = clf.estimator_.estimators_[2].tree_
    state = t.__getstate__()
    leaf = int(np.flatnonzero(state["nodes"]["left_child"] == -1)[0])
    state["values"][leaf, 0, :] = 0
    state["values"][leaf, 0, :2] = [1 / 3 - 1e-9, 2 / 3 + 1e-9]
    t.__setstate__(state)
    return clf


def _part_models():
    rng = np.random.default_rng(7)
    X, y = _shape_contexts(rng, 400), rng.integers(0, N_PARTS, 400)
    y[y == 5] = 6                                                       # a part never seen: its column is 0
    forest = {"n_estimators": 6, "max_depth": 8}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        yield "rf", PartClassifier(rf_params=forest, n_jobs=1).fit(X, y)
        yield "rf not counts", _not_counts(PartClassifier(rf_params=forest, n_jobs=1).fit(X, y))
        yield "svm", PartClassifier(kind="svm", svm_params={"max_iter": 100}).fit(X[:250], y[:250])


@pytest.mark.parametrize("compact", [True, False])
@pytest.mark.parametrize("label,model", list(_part_models()), ids=lambda v: v if isinstance(v, str) else "")
def test_part_probabilities_equal_the_fitted_classifiers(tmp_path, label, model, compact):
    """Both tree encodings; a forest whose leaves are not counts walks in numpy, the others through FlatForest,
    and the SVMs after the float32 scaler."""
    path = tmp_path / "c.npz"
    serialize.dump(model, path, compact=compact)
    full, light = serialize.load(path), serialize.load(path, runtime=True)
    assert type(light) is predictors.PartModel
    X = _shape_contexts(np.random.default_rng(8), 60)
    if model.kind == "rf":
        trees = {type(t.tree_).__name__ for t in light.estimator_.estimators_}
        assert trees == ({"TreeTable"} if not compact else {"LazyTree"} if label == "rf"
                         else {"LazyTree", "TreeTable"})                # the one tree that is not counts, in full
        assert (light._forest() is None) == (label == "rf not counts")
        X[3, :5] = np.nan                                               # NaN follows missing_go_to_left
    want = full.predict_proba(X)
    assert np.array_equal(light.predict_proba(X), want)
    assert np.array_equal(light.predict(X), full.predict(X))
    if model.kind == "rf":                                              # the numpy walk equals scikit-learn's own
        assert np.array_equal(light.estimator_.predict_proba(X), full.estimator_.predict_proba(X))


def test_predict_only_objects_are_not_saved(tmp_path):
    model = dict(_orientation_models())["linear"]
    light = _both(model, tmp_path / "o.npz")[1]
    with pytest.raises(serialize.SerializationError, match="cannot store"):
        serialize.dump(light, tmp_path / "again.npz")
    assert serialize.stored_name(light) == "models.estimators.orientation.OrientationRegressor"


def test_node_table_copy_is_scikit_learns():
    from sklearn.tree._tree import NODE_DTYPE

    assert serialize._NODE_DTYPE == NODE_DTYPE


def test_every_trusted_class_but_plain_data_has_a_predict_only_class():
    assert set(serialize.RUNTIME) == set(serialize.TRUSTED) - {"models.descriptors.shape_context.DescriptorConfig"}
    for full, light in serialize.RUNTIME.items():
        assert serialize._resolve(full, runtime=True).__module__ == "models.estimators.predictors", light


def _assert_same_predictions(full, light, rng):
    if hasattr(full, "predict_proba"):
        if full.kind == "rf" and full.estimator_.n_jobs not in (None, 1):
            full.estimator_.n_jobs = 1          # threads add trees in completion order (FlatForest: tree order)
        X = _shape_contexts(rng, 200, full.n_features_in_)
        assert np.array_equal(light.predict_proba(X), full.predict_proba(X))
    else:
        X = _descriptors(rng, 40, full.n_features_in_)
        assert np.array_equal(light.predict(X), full.predict(X))


def _versions(root):
    """(name, version) of every stored estimator (not the body model, not the runtime settings)."""
    return [(p.parent.name, p.name) for p in sorted(root.glob("*/v*"))
            if json.loads((p / "card.json").read_text()).get("model_class", "").startswith("models.estimators.")]


@pytest.mark.skipif(not DEFAULT_ROOT.is_dir(), reason="no trained default artifacts (make train)")
@pytest.mark.parametrize("name,version", _versions(DEFAULT_ROOT) if DEFAULT_ROOT.is_dir() else [])
def test_every_stored_default_model_predicts_the_same_loaded_either_way(name, version):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", artifacts.LibraryVersionWarning)
        full, card = artifacts.load(name, version, root=DEFAULT_ROOT)
        light, _ = artifacts.load(name, version, root=DEFAULT_ROOT, runtime=True)
    assert type(light).__module__ == "models.estimators.predictors"
    assert serialize.stored_name(light) == serialize.current_name(card["model_class"])
    _assert_same_predictions(full, light, np.random.default_rng(9))


@pytest.mark.parametrize("name", ["orientation_linear", "parts_rf"])
def test_legacy_fixtures_predict_their_stored_outputs_loaded_either_way(name):
    ref = np.load(LEGACY / "inputs.npz")
    light, _ = artifacts.load(name, root=LEGACY, runtime=True)
    if name == "parts_rf":
        assert np.array_equal(light.predict_proba(ref["parts_X"]), ref["parts_p"])
    else:
        np.testing.assert_allclose(light.predict(ref["orientation_X"]), ref["orientation_y"], rtol=0, atol=1e-12)
    _assert_same_predictions(artifacts.load(name, root=LEGACY)[0], light, np.random.default_rng(10))


@pytest.mark.slow
def test_the_tiny_datasets_trained_models_predict_the_same_loaded_either_way(tiny_trained):
    names = ["orientation_rvm", "orientation_linear", "parts_rf", "parts_svm"]
    for name in names:
        full, _ = artifacts.load(name, root=tiny_trained.artifacts)
        light, _ = artifacts.load(name, root=tiny_trained.artifacts, runtime=True)
        _assert_same_predictions(full, light, np.random.default_rng(11))
