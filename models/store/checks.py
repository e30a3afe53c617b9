"""Checks of what a model file rebuilds, before the runtime uses it: tree node tables (``check_tree``),
typed fields (``expect_*``, used by the estimators' ``_check_loaded``) and the fitted scikit-learn
objects a model may hold (``SKLEARN_CHECKS``). Apart from ``serialize`` (the file format and its
reader) so the format and what the runtime requires of its contents are each in one place.
"""

from __future__ import annotations

import math

import numpy as np

from models.errors import HullforgeError

__all__ = ["SKLEARN_CHECKS", "SerializationError", "brief", "check_decision_tree", "check_forest", "check_pca",
           "check_ridge", "check_scaler", "check_tree", "class_label", "expect_array", "expect_float", "expect_int",
           "expect_type"]


class SerializationError(HullforgeError):
    """An object cannot be stored safely, or a model file is not one we can rebuild safely."""


def check_tree(left, right, feature, n_features: int, where: str = "tree", *, threshold=None,
               missing_go_to_left=None, weighted_n_node_samples=None, n_node_samples=None, impurity=None,
               values=None, n_classes=None, levels: bool = False):
    """Raise SerializationError unless the node table is a tree a traversal walks safely and as
    scikit-learn means it; return its depth.

    Structure: every node but the root has exactly one parent, children come after their parent and
    inside the table, a node has both children or none (so every walk from node 0 ends, and reaches
    every node); split features are in 0 .. n_features - 1. With the other fields given: thresholds of
    inner nodes finite, ``missing_go_to_left`` 0 or 1, weights and sample counts >= 0 (leaves > 0),
    impurities finite, and ``values`` (node, output, class) finite, >= 0, zero past each output's
    ``n_classes``, each leaf's fractions summing to 1 (scikit-learn normalises a leaf's row, the compiled
    walk does not: any other sum makes them disagree). With ``levels``, return the node indices of
    each depth (root first) instead of the depth."""
    left, right, feature = (np.asarray(a, dtype=np.int64) for a in (left, right, feature))
    n = len(left)
    if n == 0:
        raise SerializationError(f"{where}: tree with no nodes")
    leaf = left == -1
    inner = ~leaf

    def fail(bad, what):
        """Name the first node of ``bad`` (computed only once a whole-table test failed: loads stay fast)."""
        k = int(np.flatnonzero(bad)[0])
        raise SerializationError(f"{where}: node {k}: {what(k)}")

    if (leaf != (right == -1)).any():
        fail(leaf != (right == -1), lambda k: f"exactly one child (left {left[k]}, right {right[k]})")
    li, ri, ii = left[inner], right[inner], np.flatnonzero(inner)
    if li.size and (np.minimum(li, ri) <= ii).any():
        fail(inner & ((left <= np.arange(n)) | (right <= np.arange(n))),
             lambda k: f"child index not after its parent (left {left[k]}, right {right[k]})")
    if li.size and np.maximum(li, ri).max() >= n:
        fail(inner & ((left >= n) | (right >= n)),
             lambda k: f"child index out of range 0..{n - 1} (left {left[k]}, right {right[k]})")
    parents = np.bincount(np.concatenate([li, ri]), minlength=n)
    if (parents[1:] != 1).any():
        fail(parents[1:] != 1, lambda k: f"{parents[k + 1]} parents for node {k + 1} (a tree has exactly one)")
    fi = feature[inner]
    if fi.size and (fi.min() < 0 or fi.max() >= n_features):
        fail(inner & ((feature < 0) | (feature >= n_features)),
             lambda k: f"split feature {feature[k]} out of range 0..{n_features - 1}")
    if threshold is not None:
        thr = np.asarray(threshold, dtype=np.float64)
        if not np.isfinite(thr[inner]).all():
            fail(inner & ~np.isfinite(thr), lambda k: f"threshold {thr[k]!r}, expected a finite number")
    if missing_go_to_left is not None:
        mgl = np.asarray(missing_go_to_left)
        if mgl.min() < 0 or mgl.max() > 1:
            fail((mgl != 0) & (mgl != 1), lambda k: f"missing_go_to_left {int(mgl[k])}, expected 0 or 1")
    for name, col in (("weighted_n_node_samples", weighted_n_node_samples), ("n_node_samples", n_node_samples)):
        if col is not None:
            c = np.asarray(col, dtype=np.float64)
            if not (np.isfinite(c).all() and c.min() >= 0 and c[leaf].min() > 0):
                fail(~np.isfinite(c) | (c < 0) | (leaf & (c <= 0)),
                     lambda k, c=c, name=name: f"{name} {c[k]!r}, expected >= 0 (> 0 at a leaf)")
    if impurity is not None:
        imp = np.asarray(impurity, dtype=np.float64)
        if not np.isfinite(imp).all():
            fail(~np.isfinite(imp), lambda k: f"impurity {imp[k]!r}, expected a finite number")
    if values is not None:
        v = np.asarray(values, dtype=np.float64)
        if not (np.isfinite(v).all() and v.min() >= 0):
            fail(~np.isfinite(v).all(axis=(1, 2)) | (v < 0).any(axis=(1, 2)), lambda k: "values not finite and >= 0")
        for o, c in enumerate(np.asarray(n_classes) if n_classes is not None else ()):
            if int(c) < v.shape[2] and v[:, o, int(c):].any():
                fail(v[:, o, int(c):].any(axis=1), lambda k, c=c: f"values past the {c} classes")
        off = np.abs(v.sum(axis=2) - 1.0).max(axis=1) > 1e-9
        if (off & leaf).any():
            fail(off & leaf, lambda k: f"leaf class fractions sum to {v[k].sum(axis=1).tolist()}, expected 1")
    # depth by levels: each pass moves the frontier one level down (children of the frontier's inner nodes)
    depth, level, out = 0, np.array([0]), []
    while True:
        out.append(level)
        level = level[inner[level]]
        if level.size == 0:
            return out if levels else depth
        level = np.concatenate([left[level], right[level]])
        depth += 1


def brief(value) -> str:
    """A short repr of a plain value for an error line; only the type of anything else (a rebuilt object's
    repr would run its methods on possibly incomplete state)."""
    if value is None or isinstance(value, bool | int | float | str | list | tuple | dict | np.generic):
        return repr(value) if len(repr(value)) <= 40 else repr(value)[:37] + "..."
    return f"a {type(value).__name__}"


def class_label(cls: type) -> str:
    """The short name of ``cls`` in an error line: a predict-only class (``serialize.RUNTIME``) goes by the class
    a model file names, so a refusal reads the same however the file was loaded."""
    from models.store.serialize import stored_class

    return stored_class(cls).rpartition(".")[2]


def expect_type(value, field: str, cls: type | tuple[type, ...]):
    """``value`` if it is an instance of ``cls``; else ValueError naming ``field``."""
    if not isinstance(value, cls):
        names = " or ".join("None" if c is type(None) else f"a {class_label(c)}"
                            for c in (cls if isinstance(cls, tuple) else (cls,)))
        raise ValueError(f"{field}: expected {names}, got {class_label(type(value))}"
                         + (f" {brief(value)}" if isinstance(value, int | float | str | list | tuple | dict) else ""))
    return value


def expect_int(value, field: str, lo: int | None = None, hi: int | None = None) -> int:
    """``value`` as an int if it is an integer (not a bool) in ``lo .. hi``; else ValueError naming ``field``."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer):
        raise ValueError(f"{field}: expected an integer, got {brief(value)}")
    v = int(value)
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise ValueError(f"{field}: {v} out of range {lo}..{hi}")
    return v


def expect_float(value, field: str, lo: float | None = None, *, positive: bool = False) -> float:
    """``value`` as a finite float (a real number or a 0-d numeric array); else ValueError naming ``field``."""
    if isinstance(value, np.ndarray) and value.shape == () and value.dtype.kind in "iuf":
        value = value[()]
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{field}: expected a number, got {brief(value)}")
    v = float(value)
    if not math.isfinite(v) or (lo is not None and v < lo) or (positive and v <= 0):
        raise ValueError(f"{field}: {v!r}, expected a finite number" + (" > 0" if positive else
                                                                          "" if lo is None else f" >= {lo}"))
    return v


def expect_array(value, field: str, shape: tuple, kinds: str = "f", *, finite: bool = True) -> np.ndarray:
    """``value`` if it is an array of a dtype kind in ``kinds`` (``"f"`` float, ``"iu"`` integer, ``"b"``)
    whose shape matches ``shape`` (an int per axis, None for any), with only finite numbers when
    ``finite``; else ValueError naming ``field``. Integer-valued float arrays count as integers for
    ``"iu"`` (classes are stored as floats by some estimators)."""
    if not isinstance(value, np.ndarray):
        raise ValueError(f"{field}: expected an array, got a {type(value).__name__}")
    kind = value.dtype.kind
    ok = kind in kinds and not value.dtype.names
    if not ok and kind == "f" and "i" in kinds:
        ok = bool(np.isfinite(value).all() and (value == np.round(value)).all())
    if not ok:
        raise ValueError(f"{field}: dtype {value.dtype}, expected {'/'.join(_KIND_NAMES[k] for k in kinds)}")
    if value.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, value.shape, strict=True)):
        want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
        raise ValueError(f"{field}: shape {value.shape}, expected {want}")
    if finite and kind in "fc" and not np.isfinite(value).all():
        raise ValueError(f"{field}: non-finite values")
    return value


_KIND_NAMES = {"f": "float", "i": "integer", "u": "unsigned integer", "b": "bool"}


def check_scaler(obj) -> None:
    """A fitted ``StandardScaler``'s attributes (or ``models.estimators.predictors.Scaler``'s)."""
    d = expect_int(obj.n_features_in_, "n_features_in_", 1)
    for name in ("with_mean", "with_std"):
        expect_type(getattr(obj, name), name, bool)
    for name in ("mean_", "var_"):
        if getattr(obj, name) is not None:
            expect_array(getattr(obj, name), name, (d,))
    if obj.with_mean and obj.mean_ is None:
        raise ValueError("mean_: missing, with_mean is set")
    if obj.scale_ is not None:
        if (expect_array(obj.scale_, "scale_", (d,)) <= 0).any():
            raise ValueError("scale_: expected values > 0")
    elif obj.with_std:
        raise ValueError("scale_: missing, with_std is set")


def check_pca(obj) -> None:
    """A fitted ``PCA``'s attributes (or ``PCAProjection``'s)."""
    k = expect_int(obj.n_components_, "n_components_", 1)
    d = expect_int(obj.n_features_in_, "n_features_in_", 1)
    expect_array(obj.components_, "components_", (k, d))
    expect_array(obj.mean_, "mean_", (d,))
    if expect_type(obj.whiten, "whiten", bool) and (expect_array(obj.explained_variance_, "explained_variance_",
                                                                  (k,)) <= 0).any():
        raise ValueError("explained_variance_: expected values > 0 (whiten divides by them)")


def check_ridge(obj) -> None:
    """A fitted ``Ridge``'s attributes (or ``LinearModel``'s)."""
    d = expect_int(obj.n_features_in_, "n_features_in_", 1)
    coef = obj.coef_
    if isinstance(coef, np.ndarray) and coef.ndim == 2:
        expect_array(coef, "coef_", (None, d))
        expect_array(np.asarray(obj.intercept_, dtype=np.float64) if isinstance(obj.intercept_, float)
                     else obj.intercept_, "intercept_", (len(coef),))
    else:
        expect_array(coef, "coef_", (d,))
        expect_float(obj.intercept_, "intercept_")


def check_decision_tree(obj, tree_types: tuple[type, ...]) -> None:
    """A fitted ``DecisionTreeClassifier``'s attributes (or ``TreeModel``'s) whose ``tree_`` is one of
    ``tree_types`` (the trees ``models.store.serialize`` decodes)."""
    t = expect_type(obj.tree_, "tree_", tree_types)
    if expect_int(obj.n_features_in_, "n_features_in_", 1) != t.n_features:
        raise ValueError(f"n_features_in_: {obj.n_features_in_}, its tree_ has {t.n_features}")
    if expect_int(obj.n_outputs_, "n_outputs_", 1, 1) != t.n_outputs:
        raise ValueError(f"n_outputs_: {obj.n_outputs_}, its tree_ has {t.n_outputs} (single output only)")
    n_classes = expect_int(obj.n_classes_, "n_classes_", 1)
    if list(t.n_classes) != [n_classes] or t.max_n_classes != n_classes:
        raise ValueError(f"n_classes_: {n_classes}, its tree_ has {list(t.n_classes)}")
    expect_array(obj.classes_, "classes_", (n_classes,), "iuf")
    expect_int(obj.max_features_, "max_features_", 1, t.n_features)


def check_forest(obj, tree_class: type) -> None:
    """A fitted ``RandomForestClassifier``'s attributes (or ``ForestModel``'s) whose trees are ``tree_class``."""
    trees = expect_type(obj.estimators_, "estimators_", list)
    for name in ("estimator", "estimator_"):                 # templates scikit-learn asks for its tags
        if hasattr(obj, name):
            expect_type(getattr(obj, name), name, tree_class)
    if not trees:
        raise ValueError("estimators_: no trees")
    d = expect_int(obj.n_features_in_, "n_features_in_", 1)
    if expect_int(obj.n_estimators, "n_estimators", 1) != len(trees):
        raise ValueError(f"n_estimators: {obj.n_estimators}, estimators_ holds {len(trees)} trees")
    expect_int(obj.n_outputs_, "n_outputs_", 1, 1)
    n_classes = expect_int(obj.n_classes_, "n_classes_", 1)
    classes = expect_array(obj.classes_, "classes_", (n_classes,), "iuf")
    if (np.diff(classes) <= 0).any():
        raise ValueError("classes_: expected strictly increasing labels")
    if obj.n_jobs is not None:                               # both used by scikit-learn's predict_proba
        expect_int(obj.n_jobs, "n_jobs", -1, 1024)
    expect_int(obj.verbose, "verbose", 0, 1000)
    for i, t in enumerate(trees):
        expect_type(t, f"estimators_[{i}]", tree_class)
        if t.n_features_in_ != d or t.n_classes_ != n_classes:
            raise ValueError(f"estimators_[{i}]: {t.n_features_in_} features and {t.n_classes_} classes, the forest "
                             f"has {d} and {n_classes}")


def _sklearn_decision_tree(obj) -> None:
    from sklearn.tree._tree import Tree

    from models.store.serialize import LazyTree

    check_decision_tree(obj, (Tree, LazyTree))


def _sklearn_forest(obj) -> None:
    from sklearn.tree import DecisionTreeClassifier

    check_forest(obj, DecisionTreeClassifier)


#: Checks of rebuilt fitted scikit-learn objects (ours, and the predict-only classes of
#: ``models.estimators.predictors``, define ``_check_loaded``, which call the same checks): each raises
#: ValueError whose message starts with the attribute. Unfitted ones (an ensemble's template) predict nothing.
SKLEARN_CHECKS = {
    "sklearn.preprocessing.StandardScaler": check_scaler,
    "sklearn.decomposition.PCA": check_pca,
    "sklearn.linear_model.Ridge": check_ridge,
    "sklearn.tree.DecisionTreeClassifier": _sklearn_decision_tree,
    "sklearn.ensemble.RandomForestClassifier": _sklearn_forest,
}
