"""Estimators to plain arrays + JSON and back, without pickle: the artifact model file format.

Why not pickle (or joblib): unpickling calls whatever the file names, so a planted model file runs code
on ``load``; a hash beside the file detects damage, not tampering. Why not skops: its loader is itself a
general object-graph rebuilder (trusted-type lists, ``__setstate__`` of whatever is allowed) with a
security record of its own, and it would be a runtime dependency for what is, here, a handful of
estimators made of arrays. Our format is a plain ``.npz`` (a zip of ``.npy`` files, read with
``allow_pickle=False``) plus one JSON document (member ``__state__``) describing how to rebuild:

- JSON values stay JSON; tuples, dicts, non-finite floats, arrays and numpy scalars are tagged
  (``{"$tuple": [...]}``, ``{"$dict": {...}}``, ``{"$float": "nan"}``, ``{"$array": "a3"}``, ...);
- an object is ``{"$object": "<public dotted name>", "state": {...}}`` and only the classes in
  ``TRUSTED`` can be named: each is rebuilt by ``cls.__new__`` plus its attribute dict (dataclasses
  through their constructor), so no ``__reduce__``/``__setstate__`` of the file's choosing ever runs;
- a scikit-learn tree is its node table: ``left_child``, ``right_child``, ``feature``, ``threshold``, ...
  and the per-node class distributions. The trees of a forest share one array per field (rows
  ``[start, stop)`` per tree, ``{"$slice": [member, start, stop]}``), so a 300-tree forest is a dozen
  flat arrays, the same ones ``models.estimators.forest`` evaluates.
- ``hullforge-npz/2`` (what ``dump`` writes; ``/1`` files still load) deflates the zip and stores a tree
  whose leaves are integer class counts (a bootstrap forest's: sample weights are multiplicities) in the
  compact encoding ``{"$sklearn_tree_compact": ...}``: one bit per node for "leaf" and one for
  ``missing_go_to_left``; per inner node its right child (int32; the left one is the next node in
  scikit-learn's depth-first order), split feature (uint16) and threshold as the largest float32 below it
  (``round_down_f32``: the same decision for every input); per leaf its ``n_node_samples`` and its non-zero
  class counts (class, count: uint8 / uint16 or wider when needed). Weights, values and the Gini impurity
  of every node and the counts of inner nodes are derived from these (``_expand_compact``) when the tree is
  first used: a loaded compact tree is a ``LazyTree`` holding the checked arrays, and
  ``models.estimators.forest`` lays its table out from them without the node tables. The writer decodes
  each tree again and keeps the compact form only when every field comes back equal (the thresholds as
  rounded), so anything else (non-integer weights, another criterion's impurity, which is then stored) is
  stored in full: 305 bytes per node (31 classes) become about 17, 4.4-7.5 deflated.

Loading validates every array against what the runtime does with it, before anything predicts: the
walks over a node table (scikit-learn's Cython one and ``models.estimators.forest``'s compiled one) trust
it, so an out-of-range child or split feature reads outside memory and a NaN threshold, a negative weight
or an empty leaf silently changes a prediction. So: arrays are native-endian and never structured; each
tree is a tree (every node but the root has exactly one parent, children after it), with finite
thresholds, ``missing_go_to_left`` 0 or 1, non-negative weights and leaf class fractions that sum to 1;
each rebuilt object passes its class's check (``SKLEARN_CHECKS`` for scikit-learn's, a ``_check_loaded`` method
for ours: shapes, widths, classes, which estimator a ``kind`` holds); and a file cannot set private
attributes a class builds at run time (``_PRIVATE`` lists the ones fitted instances really have) nor
shadow a method. A failure is a SerializationError naming the file and the attribute path.

Two ways to rebuild: by default the scikit-learn objects the file names (training, re-saving,
``check_estimator``); with ``load(path, runtime=True)``, what the pose runtime loads, each trusted class as its
predict-only class of ``models.estimators.predictors`` (``RUNTIME``) and a full node table as a ``TreeTable``,
so inference imports no scikit-learn (~0.5 s of CPU a process, with the ``scipy.stats`` it imports). The
checks are the same either way and a refusal is the same line. What only scikit-learn reads is checked only
when it is built: its parameters' presence (``get_params``, tags) and that no state shadows its methods.

Bytes are reproducible: zip entries carry a fixed timestamp and arrays are numbered in visiting order.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import os
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from models.store.checks import SKLEARN_CHECKS, SerializationError, check_tree, expect_int

__all__ = ["FORMAT", "FORMATS", "MOVED", "RUNTIME", "TRUSTED", "SerializationError", "TreeTable", "round_down_f32",
           "current_name", "stored_class", "stored_name", "dump", "load", "encode", "decode", "compact_tree"]

#: The only classes a model file may name (public import paths). Everything else is refused on save
#: and on load.
TRUSTED = (
    "sklearn.preprocessing.StandardScaler",
    "sklearn.decomposition.PCA",
    "sklearn.linear_model.Ridge",
    "sklearn.ensemble.RandomForestClassifier",
    "sklearn.tree.DecisionTreeClassifier",
    "models.estimators.rvm.RVR",
    "models.estimators.orientation.OrientationRegressor",
    "models.estimators.part_classifier.PartClassifier",
    "models.estimators.calibrated_svm.OneVsRestCalibratedSVM",
    "models.descriptors.shape_context.DescriptorConfig",
)
#: The predict-only class (``models.estimators.predictors``, no scikit-learn) each trusted class is rebuilt as by
#: ``load(path, runtime=True)``: the same attributes, the prediction without the fitting. Classes not named
#: here (``DescriptorConfig``) are rebuilt as themselves.
RUNTIME = {
    "sklearn.preprocessing.StandardScaler": "models.estimators.predictors.Scaler",
    "sklearn.decomposition.PCA": "models.estimators.predictors.PCAProjection",
    "sklearn.linear_model.Ridge": "models.estimators.predictors.LinearModel",
    "sklearn.ensemble.RandomForestClassifier": "models.estimators.predictors.ForestModel",
    "sklearn.tree.DecisionTreeClassifier": "models.estimators.predictors.TreeModel",
    "models.estimators.rvm.RVR": "models.estimators.predictors.RVRModel",
    "models.estimators.orientation.OrientationRegressor": "models.estimators.predictors.OrientationModel",
    "models.estimators.part_classifier.PartClassifier": "models.estimators.predictors.PartModel",
    "models.estimators.calibrated_svm.OneVsRestCalibratedSVM": "models.estimators.predictors.CalibratedSVMModel",
}
_STORED_AS = {light: full for full, light in RUNTIME.items()}
#: Dotted class paths that artifacts written by earlier layouts of ``models`` name (in their cards and
#: model files), and the trusted path of each class now. Loading maps them; saving writes the new path.
MOVED = {
    "models.rvm.RVR": "models.estimators.rvm.RVR",
    "models.orientation.OrientationRegressor": "models.estimators.orientation.OrientationRegressor",
    "models.part_classifier.PartClassifier": "models.estimators.part_classifier.PartClassifier",
    "models.calibrated_svm.OneVsRestCalibratedSVM": "models.estimators.calibrated_svm.OneVsRestCalibratedSVM",
    "models.descriptors.DescriptorConfig": "models.descriptors.shape_context.DescriptorConfig",
    "models.body.BodyModel": "models.body.model.BodyModel",
}
#: Cap on a model file's members, uncompressed, from its zip directory before anything is inflated: the
#: default forest in the full tree format is ~250 MB, so 8x that is no model but a memory bomb.
MAX_MODEL_BYTES = 2 << 30
STATE_MEMBER = "__state__"
#: The format ``dump`` writes; ``load`` reads every one of ``FORMATS``. ``/2`` is ``/1`` plus the compact tree
#: encoding (``_COMPACT_TREE``) in a deflated zip; ``/1`` files hold every tree as its full node table.
FORMAT = "hullforge-npz/2"
FORMAT_FULL_TREES = "hullforge-npz/1"
FORMATS = (FORMAT_FULL_TREES, FORMAT)
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)
_TREE = "$sklearn_tree"
_COMPACT_TREE = "$sklearn_tree_compact"
#: Array dtypes a model file may hold: booleans, integers, floats, complex and fixed-width strings, native
#: byte order; never object or structured (no estimator holds one, and numpy casts a structured array
#: into a numeric field without complaint).
_KINDS = set("biufcUS")
#: Private attributes that fitted instances of a trusted class really have. Any other ``_`` name in a
#: file is refused: it would be state the class builds itself (a compiled forest, a cache) taken as is.
_PRIVATE = {
    "sklearn.ensemble.RandomForestClassifier": {"_n_samples", "_n_samples_bootstrap", "_sample_weight"},
    "sklearn.decomposition.PCA": {"_fit_svd_solver"},
    "models.estimators.rvm.RVR": {"_bias_active", "_single_output", "_w"},
}
#: Numeric arrays up to this many finite elements are written into the JSON (exact: Python's float repr
#: round-trips), which keeps a forest's 300 per-tree ``classes_`` out of the zip directory.
_INLINE = 64


def current_name(name: str) -> str:
    """The dotted path a class has now, for a path an artifact names (``MOVED``)."""
    return MOVED.get(name, name)


def stored_class(cls: type) -> str:
    """The dotted class a model file names for instances of ``cls``: ``cls`` itself, or for a predict-only
    class (``RUNTIME``) the class it rebuilds."""
    name = f"{cls.__module__}.{cls.__qualname__}"
    return _STORED_AS.get(name, name)


def stored_name(obj: Any) -> str:
    """``stored_class`` of ``obj``'s class: what its card's ``model_class`` says."""
    return stored_class(type(obj))


def _resolve(name: str, runtime: bool = False) -> type:
    name = current_name(name)
    if name not in TRUSTED:
        raise SerializationError(f"type {name!r} is not in the trusted types {list(TRUSTED)}")
    module, _, attr = (RUNTIME.get(name, name) if runtime else name).rpartition(".")
    return getattr(importlib.import_module(module), attr)


def _public_name(cls: type) -> str | None:
    for name in TRUSTED:
        module, _, attr = name.rpartition(".")
        if attr == cls.__name__ and cls.__module__.split(".")[0] == module.split(".")[0]:
            if _resolve(name) is cls:
                return name
    return None


class _Writer:
    def __init__(self, compact: bool = True):
        self.compact = compact
        self.arrays: dict[str, np.ndarray] = {}
        self.groups: dict[tuple, tuple[str, list[np.ndarray], int]] = {}

    def array(self, a: np.ndarray) -> str:
        if a.dtype.kind not in _KINDS or a.dtype.names:
            raise SerializationError(f"array of dtype {a.dtype} cannot be stored without pickle "
                                     "(numbers, booleans and strings only)")
        if not a.dtype.isnative:
            a = a.astype(a.dtype.newbyteorder("="))
        key = f"a{len(self.arrays)}"
        self.arrays[key] = np.ascontiguousarray(a)
        return key

    def rows(self, group: str, a: np.ndarray) -> list:
        """Append ``a`` to the shared array of ``group`` (same dtype and trailing shape); return a slice ref."""
        a = np.ascontiguousarray(a)
        gkey = (group, a.dtype.str, a.shape[1:])
        if gkey not in self.groups:
            self.groups[gkey] = (f"{group}.{len(self.groups)}", [], 0)
        member, parts, n = self.groups[gkey]
        parts.append(a)
        self.groups[gkey] = (member, parts, n + len(a))
        return [member, n, n + len(a)]

    def finish(self) -> dict[str, np.ndarray]:
        out = dict(self.arrays)
        for member, parts, _ in self.groups.values():
            out[member] = np.concatenate(parts) if len(parts) > 1 else parts[0]
        return out


def _encode_float(x: float):
    if math.isfinite(x):
        return x
    return {"$float": "nan" if x != x else ("inf" if x > 0 else "-inf")}


def _encode_tree(tree, w: _Writer) -> dict:
    st = tree.__getstate__()
    nodes = st["nodes"]
    n_features, n_classes, n_outputs = tree.__reduce__()[1]
    head = {"n_features": int(n_features), "n_classes": [int(c) for c in np.asarray(n_classes)],
            "n_outputs": int(n_outputs), "max_depth": int(st["max_depth"]), "node_count": int(st["node_count"])}
    spec = _compact_tree(head, nodes, st["values"]) if w.compact else None
    if spec is not None:
        return {_COMPACT_TREE: {**head, **{k: v if isinstance(v, str) else w.rows(f"ctree.{k}", v)
                                           for k, v in spec.items()}}}
    return {_TREE: {**head, "nodes": {f: w.rows(f"tree.{f}", nodes[f]) for f in nodes.dtype.names},
                    "values": w.rows("tree.values", st["values"])}}


def _uint(a: np.ndarray, *dtypes) -> np.ndarray | None:
    """``a`` as the first of ``dtypes`` that holds all of its values, or None."""
    for dt in dtypes:
        if a.size == 0 or (a.min() >= 0 and a.max() <= np.iinfo(dt).max):
            return a.astype(dt)
    return None


def round_down_f32(thr: np.ndarray) -> np.ndarray:
    """The largest float32 <= each float64 threshold.

    Why it is lossless: scikit-learn casts every input to float32 and sends ``x`` left when ``x <= t``
    (``x`` promoted to float64; a NaN never compares, it follows ``missing_go_to_left``). Let ``t'`` be the
    largest float32 <= ``t``. If ``x <= t'`` then ``x <= t' <= t``. If ``x <= t``, ``x`` is a float32 <= ``t``,
    so ``x <= t'`` because ``t'`` is the largest such. So ``x <= t  <=>  x <= t'`` for every float32 ``x``:
    every walk, hence every prediction, is bit for bit the same. (Above the float32 range ``t'`` is the
    largest finite float32; below it ``t'`` is -inf, which a model file does not store: such a tree is
    written in full.)"""
    thr = np.asarray(thr, dtype=np.float64)
    with np.errstate(over="ignore"):
        t32 = thr.astype(np.float32)
    up = t32.astype(np.float64) > thr
    t32[up] = np.nextafter(t32[up], np.float32(-np.inf))
    return t32


def _compact_tree(head: dict, nodes: np.ndarray, values: np.ndarray) -> dict | None:
    """The arrays of the compact encoding of one tree, or None when it would not give back the same
    tree (leaves that are not integer counts, several outputs, > 65536 features, a threshold beyond
    float32): checked by decoding it and comparing every field."""
    left = nodes["left_child"]
    leaf = left == -1
    inner = ~leaf
    if head["n_outputs"] != 1 or head["n_features"] > 2**16 or values.shape[1] != 1:
        return None
    w = nodes["weighted_n_node_samples"][leaf]
    with np.errstate(invalid="ignore", over="ignore"):
        num = np.round(values[leaf, 0, :] * w[:, None])
    if not (np.isfinite(num).all() and (num >= 0).all() and num.max(initial=0) < 2**32):
        return None
    nz = num > 0
    cls = np.nonzero(nz)[1]
    thr = round_down_f32(nodes["threshold"][inner])
    mgl = nodes["missing_go_to_left"]
    if not np.isfinite(thr).all():
        return None
    spec = {
        "leaf": np.packbits(leaf),
        "right": _uint(nodes["right_child"][inner], np.int32),
        "feature": _uint(nodes["feature"][inner], np.uint16),
        "threshold": thr,
        "missing_go_to_left": np.packbits(mgl) if mgl.max() <= 1 else None,
        "leaf_n": _uint(nz.sum(axis=1), np.uint8, np.uint16),
        "leaf_class": _uint(cls, np.uint8, np.uint16),
        "leaf_count": _uint(num[nz].astype(np.int64), np.uint16, np.uint32),
        "leaf_samples": _uint(nodes["n_node_samples"][leaf], np.uint16, np.uint32),
    }
    if not np.array_equal(left[inner], np.flatnonzero(inner) + 1):
        spec["left"] = _uint(left[inner], np.int32)
    if any(v is None for v in spec.values()):
        return None
    try:
        got, got_values, imp = _expand_compact(head, spec, lambda k, dt, n: spec[k], "tree")
    except SerializationError:
        return None
    if not np.array_equal(imp, nodes["impurity"]):
        spec["impurity"] = nodes["impurity"].astype(np.float64)
        got["impurity"] = spec["impurity"]
    want = nodes.copy()
    want["threshold"][inner] = thr
    same = all(np.array_equal(got[f], want[f]) for f in nodes.dtype.names)
    return spec if same and np.array_equal(got_values, values) else None


#: The compact encoding's arrays: (dtypes it may have, rows: "inner" nodes, "leaf" nodes, leaf "entries",
#: "bits" (``np.packbits`` of one bit per node, unused bits 0) or "node"). A member of any other dtype or
#: length is refused. ``left`` is stored only when a left child is not the next node (depth-first order).
_COMPACT_FIELDS = {
    "leaf": (("u1",), "bits"),
    "left": (("<i4",), "inner"),
    "right": (("<i4",), "inner"),
    "feature": (("<u2",), "inner"),
    "threshold": (("<f4",), "inner"),
    "missing_go_to_left": (("u1",), "bits"),
    "leaf_n": (("u1", "<u2"), "leaf"),
    "leaf_class": (("u1", "<u2"), "entries"),
    "leaf_count": (("<u2", "<u4"), "entries"),
    "leaf_samples": (("<u2", "<u4"), "leaf"),
    "impurity": (("<f8",), "node"),
}


def _expand_compact(head: dict, spec: dict, read, where: str, expand: bool = True):
    """(nodes, values, gini impurity) of a compact tree: every array ``read(field, dtypes, rows)`` gives is
    checked for dtype and length before use, the node table by ``check_tree`` before the counts are
    summed up over it, and the leaf entries (classes ascending in range, counts > 0) before they are scattered.
    With ``expand=False`` only the checks run (and None is returned).

    Derived on load: a leaf's ``weighted_n_node_samples`` is the sum of its class counts and its values
    the counts over it; an inner node's counts, weight and ``n_node_samples`` are the sums of its
    children's (what scikit-learn's builder stores for integer sample weights; the writer checks it, tree
    by tree); the impurity is the Gini index of the counts unless the file stores it."""
    n, n_classes = head["node_count"], head["n_classes"]

    def unpack(field):
        bits = read(field, _COMPACT_FIELDS[field][0], (n + 7) // 8)
        if np.unpackbits(bits)[n:].any():
            raise SerializationError(f"{where}: compact field {field!r}: bits set past the {n} nodes")
        return np.unpackbits(bits, count=n)

    leaf = unpack("leaf").astype(bool)
    inner = ~leaf
    ii = np.flatnonzero(inner)
    n_inner, n_leaf = len(ii), n - len(ii)
    sizes = {"inner": n_inner, "leaf": n_leaf, "bits": (n + 7) // 8, "node": n}

    def col(field, rows=None):
        dtypes, kind = _COMPACT_FIELDS[field]
        return read(field, dtypes, sizes[kind] if rows is None else rows)

    # Checked as plain columns; scikit-learn's structured node table (64 bytes a node) only when expanding.
    left, right, feature = np.full(n, -1, np.int64), np.full(n, -1, np.int64), np.full(n, -2, np.int64)
    threshold = np.full(n, -2.0)
    left[ii] = ii + 1 if "left" not in spec else col("left")
    right[ii] = col("right")
    feature[ii] = col("feature")
    threshold[ii] = col("threshold")
    missing = unpack("missing_go_to_left")
    levels = check_tree(left, right, feature, head["n_features"], where, threshold=threshold,
                        missing_go_to_left=missing, levels=True)
    if len(levels) - 1 > head["max_depth"]:
        raise SerializationError(f"{where}: tree max_depth {head['max_depth']}, but its deepest leaf is "
                                 f"{len(levels) - 1} steps from the root")
    per_leaf = col("leaf_n").astype(np.int64)
    n_entries = int(per_leaf.sum())
    cls = col("leaf_class", n_entries).astype(np.int64)
    count = col("leaf_count", n_entries).astype(np.float64)
    samples = col("leaf_samples").astype(np.float64)
    li = np.repeat(np.flatnonzero(leaf), per_leaf)
    first = np.cumsum(per_leaf) - per_leaf
    new_leaf = np.zeros(n_entries, bool)
    new_leaf[first[per_leaf > 0]] = True
    if (per_leaf == 0).any() or (count <= 0).any() or (samples <= 0).any():
        raise SerializationError(f"{where}: compact leaves: a leaf without classes, a class count 0 or no samples")
    if n_entries and (cls.max() >= n_classes[0] or (~new_leaf[1:] & (np.diff(cls) <= 0)).any()):
        raise SerializationError(f"{where}: compact field 'leaf_class': expected classes ascending in "
                                 f"0..{n_classes[0] - 1} per leaf")
    if not expand:
        if "impurity" in spec and not np.isfinite(col("impurity")).all():
            raise SerializationError(f"{where}: compact field 'impurity': expected finite numbers")
        return None
    from sklearn.tree._tree import NODE_DTYPE

    nodes = np.zeros(n, dtype=NODE_DTYPE)
    for name, column in (("left_child", left), ("right_child", right), ("feature", feature),
                         ("threshold", threshold), ("missing_go_to_left", missing)):
        nodes[name] = column
    counts = np.zeros((n, n_classes[0]))
    counts[li, cls] = count
    weight = np.zeros(n)
    weight[leaf] = counts[leaf].sum(axis=1)
    nodes["n_node_samples"][leaf] = samples
    for level in reversed(levels):                       # children before parents: sums bottom-up
        v = level[inner[level]]
        if v.size:
            a, b = nodes["left_child"][v], nodes["right_child"][v]
            counts[v] = counts[a] + counts[b]
            weight[v] = weight[a] + weight[b]
            nodes["n_node_samples"][v] = nodes["n_node_samples"][a] + nodes["n_node_samples"][b]
    nodes["weighted_n_node_samples"] = weight
    values = (counts / weight[:, None])[:, None, :]
    gini = 1.0 - (counts * counts).sum(axis=1) / (weight * weight)
    nodes["impurity"] = gini
    if "impurity" in spec:
        imp = col("impurity")
        if not np.isfinite(imp).all():
            raise SerializationError(f"{where}: compact field 'impurity': expected finite numbers")
        nodes["impurity"] = imp
    return nodes, values, gini


def encode(obj: Any, w: _Writer) -> Any:
    """The JSON tree of ``obj``; arrays go to ``w``. Raises SerializationError for untrusted types."""
    if obj is None or isinstance(obj, bool | str):
        return obj
    if isinstance(obj, np.ndarray | np.generic):
        a = np.asarray(obj)
        if a.size <= _INLINE and a.dtype.kind in "biuf" and a.dtype.byteorder in "=|" and np.isfinite(a).all():
            return {"$inline": [a.dtype.str, list(a.shape), a.ravel().tolist(), isinstance(obj, np.generic)]}
        return {"$scalar" if isinstance(obj, np.generic) else "$array": w.array(a)}
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return _encode_float(float(obj))
    if isinstance(obj, list):
        return [encode(v, w) for v in obj]
    if isinstance(obj, tuple):
        return {"$tuple": [encode(v, w) for v in obj]}
    if isinstance(obj, dict):
        bad = [k for k in obj if not isinstance(k, str)]
        if bad:
            raise SerializationError(f"dict keys must be strings, got {bad[:3]!r}")
        return {"$dict": {k: encode(v, w) for k, v in obj.items()}}
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, LazyTree):
        if w.compact:                         # its arrays as read: the compact tree the file held
            head = {"n_features": obj.n_features, "n_classes": [obj.max_n_classes], "n_outputs": 1,
                    "max_depth": obj.max_depth, "node_count": obj.node_count}
            return {_COMPACT_TREE: {**head, **{k: w.rows(f"ctree.{k}", v) for k, v in obj.arrays.items()}}}
        obj = obj.tree()
    cls = type(obj)
    if f"{cls.__module__}.{cls.__qualname__}" == "sklearn.tree._tree.Tree":
        return _encode_tree(obj, w)
    name = _public_name(cls)
    if name is None:
        raise SerializationError(
            f"cannot store a {cls.__module__}.{cls.__qualname__}: only plain data (numbers, strings, lists, "
            f"dicts, numpy arrays) and the trusted types {list(TRUSTED)} are stored without pickle")
    if dataclasses.is_dataclass(obj):
        state = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj) if f.init}
    else:
        state = obj.__getstate__() if hasattr(obj, "__getstate__") else vars(obj)
        if not isinstance(state, dict):
            raise SerializationError(f"{name}: state is not a dict")
        state = {k: v for k, v in state.items() if k != "_sklearn_version"}
    return {"$object": name, "state": encode(state, w)}


class LazyTree:
    """A scikit-learn ``Tree`` loaded from the compact encoding, held as its checked arrays and built on
    first use of anything but its sizes and its node structure.

    Why: a fitted forest's node tables carry per node 8 bytes per class of class fractions (31 classes:
    ~310 bytes per node, ~250 MB for the default 800k-node forest) that inference never reads, since
    ``models.estimators.forest`` lays its table out from these arrays (``compact_tree``). Any other
    attribute (``value``, ``predict``, ``apply``, ...) builds the real ``Tree`` (``_expand_compact``: the
    same tree ``load`` built eagerly) once and delegates to it. Pickling keeps it lazy."""

    def __init__(self, arrays: dict, head: dict, where: str):
        self.arrays, self.head, self.where = arrays, head, where
        self.n_features = head["n_features"]
        self.n_outputs = 1
        self.n_classes = np.array(head["n_classes"], dtype=np.intp)
        self.max_n_classes = int(head["n_classes"][0])
        self.node_count = head["node_count"]
        self.max_depth = head["max_depth"]
        self._built = None

    def _inner(self) -> tuple[np.ndarray, np.ndarray]:
        leaf = np.unpackbits(self.arrays["leaf"], count=self.node_count).astype(bool)
        return leaf, np.flatnonzero(~leaf)

    @property
    def n_leaves(self) -> int:
        return int(self.node_count - len(self.arrays["right"]))

    def _on_inner(self, fill: int, values) -> np.ndarray:
        """(node_count,) intp in scikit-learn's layout: ``values(inner node indices)`` on the inner nodes,
        ``fill`` on the leaves."""
        _, ii = self._inner()
        out = np.full(self.node_count, fill, dtype=np.intp)
        out[ii] = values(ii)
        return out

    @property
    def children_left(self) -> np.ndarray:
        return self._on_inner(-1, lambda ii: self.arrays["left"] if "left" in self.arrays else ii + 1)

    @property
    def children_right(self) -> np.ndarray:
        return self._on_inner(-1, lambda ii: self.arrays["right"])

    @property
    def feature(self) -> np.ndarray:
        return self._on_inner(-2, lambda ii: self.arrays["feature"])

    def tree(self):
        """The scikit-learn ``Tree`` (built on the first call)."""
        if self._built is None:
            from sklearn.tree._tree import Tree

            spec = self.arrays
            nodes, values, _ = _expand_compact(self.head, spec, lambda field, dtypes, rows: spec[field], self.where)
            t = Tree(self.n_features, self.n_classes, 1)
            t.__setstate__({"max_depth": self.max_depth, "node_count": self.node_count, "nodes": nodes,
                            "values": np.ascontiguousarray(values)})
            self._built = t
        return self._built

    def __getattr__(self, name: str):
        from sklearn.tree._tree import Tree

        if name.startswith("__") or name in ("arrays", "head", "where", "_built") or not hasattr(Tree, name):
            raise AttributeError(name)            # (a probe for what no Tree has builds nothing)
        return getattr(self.tree(), name)

    def __reduce__(self):                # pickled (a process pool, a deep copy) as the arrays, not the node tables
        return (LazyTree, (self.arrays, self.head, self.where))


class TreeTable:
    """A full node table (``$sklearn_tree``) as a predict-only load holds it: the checked columns under the names
    of scikit-learn's ``Tree`` attributes that ``models.estimators.forest`` and ``ForestModel.predict_proba`` read."""

    def __init__(self, nodes: np.ndarray, values: np.ndarray, n_features: int, n_classes: np.ndarray,
                 max_depth: int):
        self.children_left, self.children_right = nodes["left_child"], nodes["right_child"]
        self.feature, self.threshold = nodes["feature"], nodes["threshold"]
        self.missing_go_to_left = nodes["missing_go_to_left"]
        self.weighted_n_node_samples, self.n_node_samples = nodes["weighted_n_node_samples"], nodes["n_node_samples"]
        self.impurity = nodes["impurity"]
        self.value = values
        self.n_features, self.n_outputs = int(n_features), int(values.shape[1])
        self.n_classes = np.asarray(n_classes, dtype=np.intp)
        self.max_n_classes = int(values.shape[2])
        self.node_count, self.max_depth = len(nodes), int(max_depth)


def compact_tree(estimator) -> dict | None:
    """The arrays of the compact encoding ``estimator.tree_`` was loaded from, as ``_COMPACT_FIELDS``
    describes them and ``_expand_compact`` checked them, plus ``n_features``, ``n_classes`` and
    ``node_count``; None when it was not loaded from one."""
    t = getattr(estimator, "tree_", None)
    if not isinstance(t, LazyTree):
        return None
    return {**t.arrays, "n_features": t.n_features, "n_classes": t.max_n_classes, "node_count": t.node_count}


class _Reader:
    def __init__(self, npz, path, fmt=FORMAT, runtime: bool = False):
        self.npz, self.path, self.cache, self.format, self.runtime = npz, path, {}, fmt, runtime

    def member(self, key) -> np.ndarray:
        if not isinstance(key, str) or key == STATE_MEMBER or key not in self.npz.files:
            raise SerializationError(f"{self.path}: array {key!r} missing")
        if key not in self.cache:
            a = _read_member(self.npz, key, self.path)
            if a.dtype.kind not in _KINDS or a.dtype.names or not a.dtype.isnative:
                raise SerializationError(f"{self.path}: array {key!r} has dtype {a.dtype}, expected a native-endian "
                                         "number, boolean or string dtype")
            self.cache[key] = a
        return self.cache[key]

    def rows(self, ref) -> np.ndarray:
        if not (isinstance(ref, list) and len(ref) == 3 and all(isinstance(v, int) for v in ref[1:])):
            raise SerializationError(f"{self.path}: bad slice reference {ref!r}")
        a = self.member(ref[0])
        start, stop = ref[1], ref[2]
        if not 0 <= start <= stop <= len(a):
            raise SerializationError(f"{self.path}: rows {start}:{stop} out of range for {ref[0]!r} ({len(a)} rows)")
        return a[start:stop]


def _read_member(npz, key: str, path) -> np.ndarray:
    """One array of the zip; a damaged member, header or an unsupported zip compression is a
    SerializationError naming it (allow_pickle=False: an object array is refused here too)."""
    try:
        return npz[key]
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, NotImplementedError) as exc:
        raise SerializationError(f"{path}: member {key!r} unreadable ({exc})") from None


def _fail(r: _Reader, msg: str):
    raise SerializationError(f"{r.path}: {msg}")


def _tree_head(spec, r: _Reader, at: str, max_outputs: int = 2**16):
    """(n_features, n_outputs, n_classes array, node_count, max_depth) of a tree description, range-checked."""
    if not isinstance(spec, dict):
        _fail(r, f"{at}: tree description is not a JSON object")
    try:
        n_features = expect_int(spec["n_features"], "n_features", 1, 2**31 - 1)
        n_outputs = expect_int(spec["n_outputs"], "n_outputs", 1, max_outputs)
        n_classes = spec["n_classes"]
        node_count = expect_int(spec["node_count"], "node_count", 1, 2**40)
        max_depth = expect_int(spec["max_depth"], "max_depth", 0, node_count - 1)
        if not (isinstance(n_classes, list) and len(n_classes) == n_outputs):
            raise ValueError(f"n_classes: expected a list of {n_outputs} class counts")
        n_classes = np.array([expect_int(c, "n_classes", 1, 2**20) for c in n_classes], dtype=np.intp)
    except KeyError as exc:
        _fail(r, f"{at}: tree description incomplete (no {exc})")
    except ValueError as exc:
        _fail(r, f"{at}: tree sizes out of range: {exc}")
    return n_features, n_outputs, n_classes, node_count, max_depth


def _decode_compact_tree(spec: dict, r: _Reader, at: str):
    """A tree of the compact encoding (``_compact_tree``), every member checked before use, as a
    ``LazyTree``."""
    n_features, _, n_classes, node_count, max_depth = _tree_head(spec, r, at, max_outputs=1)
    head = {"n_features": n_features, "n_classes": [int(n_classes[0])], "node_count": node_count,
            "max_depth": max_depth}
    where = f"{r.path}: {at}"

    def read(field, dtypes, rows):
        if field not in spec:
            _fail(r, f"{at}: compact tree description incomplete (no {field!r})")
        a = r.rows(spec[field])
        if a.dtype not in [np.dtype(d) for d in dtypes] or a.shape != (rows,):
            _fail(r, f"{at}: compact tree field {field!r}: expected {rows} rows of {' or '.join(dtypes)}, got "
                     f"{a.shape} of {a.dtype}")
        return a

    extra = set(spec) - set(_COMPACT_FIELDS) - {"n_features", "n_classes", "n_outputs", "max_depth", "node_count"}
    if extra:
        _fail(r, f"{at}: compact tree fields {sorted(extra)} unknown")
    _expand_compact(head, spec, read, where, expand=False)
    return LazyTree({k: r.rows(v) for k, v in spec.items() if k in _COMPACT_FIELDS}, head, where)


#: scikit-learn's node table (``sklearn.tree._tree.NODE_DTYPE``, which a test compares with this), for reading
#: full trees without importing scikit-learn.
_NODE_DTYPE = np.dtype({"names": ["left_child", "right_child", "feature", "threshold", "impurity", "n_node_samples",
                                  "weighted_n_node_samples", "missing_go_to_left"],
                        "formats": ["<i8", "<i8", "<i8", "<f8", "<f8", "<i8", "<f8", "u1"],
                        "offsets": [0, 8, 16, 24, 32, 40, 48, 56], "itemsize": 64})


def _decode_tree(spec: dict, r: _Reader, at: str):
    if r.runtime:
        NODE_DTYPE = _NODE_DTYPE
    else:
        from sklearn.tree._tree import NODE_DTYPE, Tree

    n_features, n_outputs, n_classes, node_count, max_depth = _tree_head(spec, r, at)
    try:
        fields = spec["nodes"]
        if not isinstance(fields, dict):
            raise ValueError("nodes: expected a JSON object")
    except KeyError as exc:
        _fail(r, f"{at}: tree description incomplete (no {exc})")
    except ValueError as exc:
        _fail(r, f"{at}: tree sizes out of range: {exc}")
    if set(fields) != set(NODE_DTYPE.names):
        _fail(r, f"{at}: tree node fields {sorted(fields)} differ from this scikit-learn's {sorted(NODE_DTYPE.names)}")
    cols = {}
    for f in NODE_DTYPE.names:                                # sizes checked against the file before allocating
        cols[f] = col = r.rows(fields[f])
        if col.dtype != NODE_DTYPE.fields[f][0] or col.shape != (node_count,):
            _fail(r, f"{at}: tree field {f!r}: expected {node_count} rows of {NODE_DTYPE.fields[f][0]}, got "
                     f"{col.shape} of {col.dtype}")
    nodes = np.empty(node_count, dtype=NODE_DTYPE)
    for f, col in cols.items():
        nodes[f] = col
    values = r.rows(spec["values"])
    want = (node_count, n_outputs, int(n_classes.max()))
    if values.dtype != np.float64 or values.shape != want:
        _fail(r, f"{at}: tree values: expected {want} float64 for {node_count} nodes, got {values.shape} "
                 f"{values.dtype}")
    depth = check_tree(nodes["left_child"], nodes["right_child"], nodes["feature"], n_features,
                       threshold=nodes["threshold"], missing_go_to_left=nodes["missing_go_to_left"],
                       weighted_n_node_samples=nodes["weighted_n_node_samples"],
                       n_node_samples=nodes["n_node_samples"], impurity=nodes["impurity"], values=values,
                       n_classes=n_classes, where=f"{r.path}: {at}")
    if depth > max_depth:
        _fail(r, f"{at}: tree max_depth {max_depth}, but its deepest leaf is {depth} steps from the root")
    if r.runtime:
        return TreeTable(nodes, np.ascontiguousarray(values), n_features, n_classes, max_depth)
    tree = Tree(n_features, n_classes, n_outputs)
    tree.__setstate__({"max_depth": max_depth, "node_count": node_count, "nodes": nodes,
                       "values": np.ascontiguousarray(values)})
    return tree


def _rebuild(name: str, cls: type, state: dict, r: _Reader, at: str):
    """``cls`` from its decoded attribute dict, then checked (``SKLEARN_CHECKS`` / ``_check_loaded``)."""
    if dataclasses.is_dataclass(cls):
        try:
            return cls(**state)
        except (TypeError, ValueError) as exc:
            _fail(r, f"{at}: {exc}")
    private = _PRIVATE.get(name, set())       # ``name``: the stored class, ``cls`` what it is rebuilt as
    label = name.rpartition(".")[2]
    for key in state:
        if key.startswith("_") and key not in private:
            _fail(r, f"{at}.{key}: private attribute of {label} that is built at run time, never read from a file")
        if hasattr(cls, key):
            _fail(r, f"{at}.{key}: would shadow {label}.{key}")
    params = cls._get_param_names() if hasattr(cls, "_get_param_names") else ()
    missing = [k for k in params if k not in state]      # scikit-learn reads every one (tags, repr, get_params)
    if missing:
        _fail(r, f"{at}.{missing[0]}: missing (a parameter of {cls.__name__})")
    obj = cls.__new__(cls)
    obj.__dict__.update(state)
    check = (None if r.runtime else SKLEARN_CHECKS.get(name)) or getattr(cls, "_check_loaded", None)
    fitted = any(k.endswith("_") and not k.startswith("__") for k in state)   # scikit-learn's own test
    if check is not None and fitted:
        try:
            check(obj)
        except AttributeError as exc:
            _fail(r, f"{at}.{getattr(exc, 'name', None) or exc}: missing")
        except (TypeError, ValueError) as exc:
            _fail(r, f"{at}.{exc}")
    return obj


def decode(node: Any, r: _Reader, at: str = "") -> Any:
    """The object of a JSON tree; ``at`` is its attribute path from the file's root (for errors)."""
    if node is None or isinstance(node, bool | int | float | str):
        return node
    if isinstance(node, list):
        return [decode(v, r, f"{at}[{i}]") for i, v in enumerate(node)]
    if not isinstance(node, dict) or len(node) not in (1, 2):
        _fail(r, f"{at or 'root'}: unexpected JSON node {str(node)[:80]!r}")
    if "$array" in node:
        return r.member(node["$array"])
    if "$inline" in node:
        try:
            dtype, shape, values, scalar = node["$inline"]
            dt = np.dtype(dtype)
            if dt.kind not in "biuf" or not dt.isnative:
                raise TypeError(dtype)
            with warnings.catch_warnings():     # numpy 1.x wraps 300 into int8 (44) with only a warning
                warnings.simplefilter("ignore", DeprecationWarning)
                a = np.array(values, dtype=dt).reshape(shape)
            if a.ravel().tolist() != values:
                raise ValueError(f"values do not fit dtype {dt}")
        except (TypeError, ValueError, OverflowError) as exc:
            _fail(r, f"{at or 'root'}: bad inline array ({exc})")
        return a[()] if scalar else a
    if "$scalar" in node:
        a = r.member(node["$scalar"])
        if a.shape != ():
            _fail(r, f"{at or 'root'}: scalar with a shape")
        return a[()]
    if "$float" in node:
        text = node["$float"]
        if text not in ("nan", "inf", "-inf"):
            _fail(r, f"{at or 'root'}: bad float {text!r}")
        return float(text)
    if "$tuple" in node:
        if not isinstance(node["$tuple"], list):
            _fail(r, f"{at or 'root'}: bad tuple")
        return tuple(decode(v, r, f"{at}[{i}]") for i, v in enumerate(node["$tuple"]))
    if "$dict" in node:
        d = node["$dict"]
        if not isinstance(d, dict):
            _fail(r, f"{at or 'root'}: bad dict")
        return {k: decode(v, r, f"{at}.{k}" if at else k) for k, v in d.items()}
    if _TREE in node:
        return _decode_tree(node[_TREE], r, at or "root")
    if _COMPACT_TREE in node and r.format != FORMAT_FULL_TREES:
        return _decode_compact_tree(node[_COMPACT_TREE], r, at or "root")
    if "$object" in node:
        try:
            name = current_name(node["$object"])
            cls = _resolve(name, r.runtime)
        except (SerializationError, TypeError) as exc:
            _fail(r, f"{at or 'root'}: {exc}")
        here = at or name.rpartition(".")[2]          # the stored class, however it is rebuilt
        state = decode(node.get("state"), r, here)
        if not isinstance(state, dict):
            _fail(r, f"{here}: {node['$object']}: state is not a dict")
        return _rebuild(name, cls, state, r, here)
    _fail(r, f"{at or 'root'}: unknown JSON node {sorted(node)!r}")


def dump(obj: Any, path: str | os.PathLike, *, compact: bool = True) -> Path:
    """Write ``obj`` as an ``.npz`` at ``path`` (exactly there: the name is not changed): ``FORMAT`` with
    compact trees, deflated; with ``compact=False``, ``FORMAT_FULL_TREES`` (full node tables, stored)."""
    w = _Writer(compact)
    state = {"format": FORMAT if compact else FORMAT_FULL_TREES, "root": encode(obj, w)}
    arrays = w.finish()
    arrays[STATE_MEMBER] = np.frombuffer(json.dumps(state, allow_nan=False).encode(), np.uint8)
    path = Path(path)
    method = zipfile.ZIP_DEFLATED if compact else zipfile.ZIP_STORED
    with zipfile.ZipFile(path, "w", method, allowZip64=True, compresslevel=6 if compact else None) as zf:
        for key in sorted(arrays):
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_TIME)
            info.compress_type = method
            with zf.open(info, "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, arrays[key], allow_pickle=False)
    return path


def load(path: str | os.PathLike, *, runtime: bool = False) -> Any:
    """Rebuild the object ``dump`` wrote. Never unpickles; refuses anything but trusted types.

    runtime: rebuild each trusted class as its predict-only class (``RUNTIME``) and full trees as
    ``TreeTable``: the same checks and predictions without importing scikit-learn (inference); the default
    rebuilds the scikit-learn objects (training, re-saving, ``check_estimator``)."""
    path = Path(path)
    with open(path, "rb") as fh:
        magic = fh.read(4)
    if magic != b"PK\x03\x04":
        hint = " (it looks like a pickle, which is never loaded)" if magic[:1] == b"\x80" else ""
        raise SerializationError(f"{path}: not a hullforge .npz model file{hint}")
    try:
        npz = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise SerializationError(f"{path}: unreadable .npz ({exc})") from exc
    with npz:
        sizes = {i.filename: i.file_size for i in npz.zip.infolist()}
        if sum(sizes.values()) > MAX_MODEL_BYTES:
            big = max(sizes, key=sizes.__getitem__)
            raise SerializationError(f"{path}: members hold {sum(sizes.values())} bytes uncompressed (largest "
                                     f"{big!r}, {sizes[big]}); expected at most {MAX_MODEL_BYTES}")
        if STATE_MEMBER not in npz.files:
            raise SerializationError(f"{path}: no {STATE_MEMBER} member: not a hullforge model file")
        raw = _read_member(npz, STATE_MEMBER, path).tobytes()
        try:
            state = json.loads(raw.decode("utf-8"))
        except (ValueError, UnicodeDecodeError, RecursionError) as exc:
            raise SerializationError(f"{path}: {STATE_MEMBER} is not JSON ({exc})") from None
        if not isinstance(state, dict) or state.get("format") not in FORMATS:
            raise SerializationError(f"{path}: format {state.get('format') if isinstance(state, dict) else None!r},"
                                     f" expected one of {list(FORMATS)}")
        r = _Reader(npz, path, state["format"], runtime)
        try:
            return decode(state.get("root"), r)
        except RecursionError:
            raise SerializationError(f"{path}: state nested too deeply") from None
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise SerializationError(f"{path}: damaged member ({exc})") from exc
