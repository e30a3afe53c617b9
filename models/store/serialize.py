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
  flat arrays, the same ones ``models.estimators.forest`` evaluates. The node table is validated before scikit-learn
  sees it (children in range and after their parent, leaves consistent, features in range), because
  scikit-learn's own traversal trusts it and an out-of-range child would read outside its memory.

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

from models.errors import HullforgeError

__all__ = ["MOVED", "TRUSTED", "SerializationError", "current_name", "dump", "load", "encode", "decode"]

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
STATE_MEMBER = "__state__"
FORMAT = "hullforge-npz/1"
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)
_TREE = "$sklearn_tree"
#: Array dtypes a model file may hold: booleans, integers, floats, complex, fixed-width strings, and
#: structured arrays of those; never object.
_KINDS = set("biufcUS")
#: Numeric arrays up to this many finite elements are written into the JSON (exact: Python's float repr
#: round-trips), which keeps a forest's 300 per-tree ``classes_`` out of the zip directory.
_INLINE = 64


class SerializationError(HullforgeError):
    """An object cannot be stored safely, or a model file is not one we can rebuild safely."""


def current_name(name: str) -> str:
    """The dotted path a class has now, for a path an artifact names (``MOVED``)."""
    return MOVED.get(name, name)


def _resolve(name: str) -> type:
    name = current_name(name)
    if name not in TRUSTED:
        raise SerializationError(f"type {name!r} is not in the trusted types {list(TRUSTED)}")
    module, _, attr = name.rpartition(".")
    return getattr(importlib.import_module(module), attr)


def _public_name(cls: type) -> str | None:
    for name in TRUSTED:
        module, _, attr = name.rpartition(".")
        if attr == cls.__name__ and cls.__module__.split(".")[0] == module.split(".")[0]:
            if _resolve(name) is cls:
                return name
    return None


class _Writer:
    def __init__(self):
        self.arrays: dict[str, np.ndarray] = {}
        self.groups: dict[tuple, tuple[str, list[np.ndarray], int]] = {}

    def array(self, a: np.ndarray) -> str:
        if a.dtype.kind not in _KINDS and not (a.dtype.kind == "V" and a.dtype.names):
            raise SerializationError(f"array of dtype {a.dtype} cannot be stored without pickle")
        if a.dtype.names and any(a.dtype[n].kind not in _KINDS for n in a.dtype.names):
            raise SerializationError(f"structured array {a.dtype} has a field that needs pickle")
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
    return {_TREE: {
        "n_features": int(n_features), "n_classes": [int(c) for c in np.asarray(n_classes)],
        "n_outputs": int(n_outputs), "max_depth": int(st["max_depth"]), "node_count": int(st["node_count"]),
        "nodes": {f: w.rows(f"tree.{f}", nodes[f]) for f in nodes.dtype.names},
        "values": w.rows("tree.values", st["values"]),
    }}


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


class _Reader:
    def __init__(self, npz, path):
        self.npz, self.path, self.cache = npz, path, {}

    def member(self, key) -> np.ndarray:
        if not isinstance(key, str) or key == STATE_MEMBER or key not in self.npz.files:
            raise SerializationError(f"{self.path}: array {key!r} missing")
        if key not in self.cache:
            a = _read_member(self.npz, key, self.path)
            if a.dtype.kind not in _KINDS and not a.dtype.names:
                raise SerializationError(f"{self.path}: array {key!r} has dtype {a.dtype}")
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


def _decode_tree(spec: dict, r: _Reader):
    from sklearn.tree._tree import NODE_DTYPE, Tree

    try:
        n_features, n_outputs = int(spec["n_features"]), int(spec["n_outputs"])
        n_classes = np.asarray(spec["n_classes"], dtype=np.intp)
        node_count, max_depth = int(spec["node_count"]), int(spec["max_depth"])
        fields = spec["nodes"]
    except (KeyError, TypeError, ValueError) as exc:
        _fail(r, f"tree description incomplete ({exc!r})")
    if set(fields) != set(NODE_DTYPE.names):
        _fail(r, f"tree node fields {sorted(fields)} differ from this scikit-learn's {sorted(NODE_DTYPE.names)}")
    if (n_classes.shape != (n_outputs,) or n_outputs < 1 or (n_classes < 1).any() or n_features < 1
            or node_count < 1 or max_depth < 0):
        _fail(r, "tree sizes out of range")
    nodes = np.empty(node_count, dtype=NODE_DTYPE)
    for f in NODE_DTYPE.names:
        col = r.rows(fields[f])
        if col.shape != (node_count,):
            _fail(r, f"tree field {f!r}: expected {node_count} rows, got {col.shape}")
        nodes[f] = col
    values = np.ascontiguousarray(r.rows(spec["values"]), dtype=np.float64)
    if values.shape != (node_count, n_outputs, int(n_classes.max())):
        _fail(r, f"tree values: shape {values.shape} does not match {node_count} nodes")
    check_tree(nodes["left_child"], nodes["right_child"], nodes["feature"], n_features, where=str(r.path))
    tree = Tree(n_features, n_classes, n_outputs)
    tree.__setstate__({"max_depth": max_depth, "node_count": node_count, "nodes": nodes, "values": values})
    return tree


def check_tree(left, right, feature, n_features: int, where: str = "tree") -> None:
    """Raise SerializationError unless the node table is a tree a traversal can walk safely from node 0:
    each child index is after its parent and inside the table, a node has both children or none, and
    split features are in range. (Children after parents means no cycles and every walk ends.)"""
    left, right, feature = (np.asarray(a, dtype=np.int64) for a in (left, right, feature))
    n = len(left)
    idx = np.arange(n)
    leaf = left == -1
    if n == 0:
        raise SerializationError(f"{where}: tree with no nodes")
    if (leaf != (right == -1)).any():
        raise SerializationError(f"{where}: a node has exactly one child")
    inner = ~leaf
    if ((left[inner] <= idx[inner]) | (right[inner] <= idx[inner]) | (left[inner] >= n) | (right[inner] >= n)).any():
        raise SerializationError(f"{where}: child index out of range or not after its parent")
    if ((feature[inner] < 0) | (feature[inner] >= n_features)).any():
        raise SerializationError(f"{where}: split feature out of range 0..{n_features - 1}")


def decode(node: Any, r: _Reader) -> Any:
    if node is None or isinstance(node, bool | int | float | str):
        return node
    if isinstance(node, list):
        return [decode(v, r) for v in node]
    if not isinstance(node, dict) or len(node) not in (1, 2):
        _fail(r, f"unexpected JSON node {str(node)[:80]!r}")
    if "$array" in node:
        return r.member(node["$array"])
    if "$inline" in node:
        try:
            dtype, shape, values, scalar = node["$inline"]
            dt = np.dtype(dtype)
            if dt.kind not in "biuf":
                raise TypeError(dtype)
            with warnings.catch_warnings():     # numpy 1.x wraps 300 into int8 (44) with only a warning
                warnings.simplefilter("ignore", DeprecationWarning)
                a = np.array(values, dtype=dt).reshape(shape)
            if a.ravel().tolist() != values:
                raise ValueError(f"values do not fit dtype {dt}")
        except (TypeError, ValueError, OverflowError) as exc:
            _fail(r, f"bad inline array ({exc})")
        return a[()] if scalar else a
    if "$scalar" in node:
        a = r.member(node["$scalar"])
        if a.shape != ():
            _fail(r, "scalar with a shape")
        return a[()]
    if "$float" in node:
        text = node["$float"]
        if text not in ("nan", "inf", "-inf"):
            _fail(r, f"bad float {text!r}")
        return float(text)
    if "$tuple" in node:
        return tuple(decode(v, r) for v in node["$tuple"])
    if "$dict" in node:
        d = node["$dict"]
        if not isinstance(d, dict):
            _fail(r, "bad dict")
        return {k: decode(v, r) for k, v in d.items()}
    if _TREE in node:
        return _decode_tree(node[_TREE], r)
    if "$object" in node:
        try:
            cls = _resolve(node["$object"])
        except SerializationError as exc:
            _fail(r, str(exc))
        state = decode(node.get("state"), r)
        if not isinstance(state, dict):
            _fail(r, f"{node['$object']}: state is not a dict")
        if dataclasses.is_dataclass(cls):
            try:
                return cls(**state)
            except (TypeError, ValueError) as exc:
                _fail(r, f"{node['$object']}: {exc}")
        obj = cls.__new__(cls)
        obj.__dict__.update(state)
        return obj
    _fail(r, f"unknown JSON node {sorted(node)!r}")


def dump(obj: Any, path: str | os.PathLike) -> Path:
    """Write ``obj`` as an ``.npz`` at ``path`` (exactly there: the name is not changed)."""
    w = _Writer()
    state = {"format": FORMAT, "root": encode(obj, w)}
    arrays = w.finish()
    arrays[STATE_MEMBER] = np.frombuffer(json.dumps(state, allow_nan=False).encode(), np.uint8)
    path = Path(path)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
        for key in sorted(arrays):
            with zf.open(zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_TIME), "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, arrays[key], allow_pickle=False)
    return path


def load(path: str | os.PathLike) -> Any:
    """Rebuild the object ``dump`` wrote. Never unpickles; refuses anything but trusted types."""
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
        if STATE_MEMBER not in npz.files:
            raise SerializationError(f"{path}: no {STATE_MEMBER} member: not a hullforge model file")
        raw = _read_member(npz, STATE_MEMBER, path).tobytes()
        try:
            state = json.loads(raw.decode("utf-8"))
        except (ValueError, UnicodeDecodeError, RecursionError) as exc:
            raise SerializationError(f"{path}: {STATE_MEMBER} is not JSON ({exc})") from None
        if not isinstance(state, dict) or state.get("format") != FORMAT:
            raise SerializationError(f"{path}: format {state.get('format') if isinstance(state, dict) else None!r},"
                                     f" expected {FORMAT!r}")
        r = _Reader(npz, path)
        try:
            return decode(state.get("root"), r)
        except RecursionError:
            raise SerializationError(f"{path}: state nested too deeply") from None
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise SerializationError(f"{path}: damaged member ({exc})") from exc
