"""Random-forest probabilities from flat node arrays in compiled code, equal to scikit-learn's.

Why: scikit-learn's ``predict_proba`` walks each tree in Cython but pays per tree for the Python call,
the ``(n, n_classes)`` gather of leaf values and the accumulation under a lock; on one frame (2000 rows)
and 300 trees that overhead dominates. Here every tree's nodes sit in one set of arrays (the layout the
artifact stores, ``models.serialize``) and one numba kernel (no threads, ``cache=True``) walks all trees
for all rows and adds each leaf's class distribution into the output.

Same numbers: the kernel takes the same path through each tree (``x <= threshold`` on the float32 input
promoted to float64, NaN following ``missing_go_to_left``), adds the trees' leaf values in tree order and
divides by the number of trees, exactly as ``RandomForestClassifier.predict_proba`` does with
``n_jobs=1``; with more jobs scikit-learn adds trees in completion order, so it differs from itself (and
from this) in the last bit. numba is imported lazily; without it ``predict_proba`` falls back to
scikit-learn's own.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

__all__ = ["FlatForest", "numba_available"]

logger = logging.getLogger(__name__)
_KERNEL = None


#: Rows walked together through one tree: their next nodes are independent loads, so the CPU overlaps
#: them instead of waiting on one unpredictable branch at a time.
BLOCK = 16


def _accumulate(X, feature, threshold, children, nan_left, roots, depth, leaf_row, leaf_start, leaf_class,
                leaf_value, out, block):
    """out[i] += leaf value of row i in every tree (plain Python; compiled by ``_kernel``).

    Leaves point to themselves, so a block of rows steps through tree t together (at most ``depth[t]``
    steps, fewer once all its rows sit at leaves) with no per-row loop exit. A leaf's distribution is
    stored sparse (its non-zero classes only): adding the zeros would not change a bit, and the table is
    several times smaller, so it stays in cache."""
    n = X.shape[0]
    nodes = np.empty(block, np.int64)
    for b0 in range(0, n, block):
        m = min(n, b0 + block) - b0
        for t in range(roots.shape[0]):
            for k in range(m):
                nodes[k] = roots[t]
            for _ in range(depth[t]):
                moved = False
                for k in range(m):
                    nd = nodes[k]
                    x = X[b0 + k, feature[nd]]
                    go = 1 if x > threshold[nd] else 0
                    if x != x:                          # NaN: scikit-learn's missing_go_to_left
                        go = 0 if nan_left[nd] else 1
                    nxt = children[nd, go]
                    moved |= nxt != nd
                    nodes[k] = nxt
                if not moved:                           # every row of the block is at its leaf
                    break
            for k in range(m):
                r = leaf_row[nodes[k]]
                for j in range(leaf_start[r], leaf_start[r + 1]):
                    out[b0 + k, leaf_class[j]] += leaf_value[j]


def _depths(children, roots, n_nodes):
    """(T,) depth of each tree, from the node table (children come after their parents)."""
    d = np.zeros(n_nodes, np.int64)
    out = np.zeros(roots.shape[0], np.int64)
    for t in range(roots.shape[0]):
        end = roots[t + 1] if t + 1 < roots.shape[0] else n_nodes
        best = 0
        for nd in range(roots[t], end):
            if children[nd, 0] != nd:
                d[children[nd, 0]] = d[nd] + 1
                d[children[nd, 1]] = d[nd] + 1
            elif d[nd] > best:
                best = d[nd]
        out[t] = best
    return out


def _kernel():
    """The compiled traversal (compiled on first use; numba caches the machine code on disk)."""
    global _KERNEL
    if _KERNEL is None:
        import numba

        _KERNEL = (numba.njit(cache=True, nogil=True)(_accumulate), numba.njit(cache=True, nogil=True)(_depths))
    return _KERNEL


def numba_available() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


@dataclass
class FlatForest:
    """All trees of a single-output forest classifier as flat arrays (global node numbers).

    feature, nan_left: (N,) per node; threshold: (N,) float32, scikit-learn's float64 threshold rounded
    down to float32 (for a float32 input ``x <= t`` then holds exactly when scikit-learn's test does);
    children: (N, 2) int32 left/right, a leaf's own number twice; roots: (T,) the first node of each
    tree; depth: (T,) steps from root to the deepest leaf; leaf_row: (N,) leaf number of a leaf (-1 for a
    split); leaf ``r``'s non-zero class fractions (its ``tree_.value`` row) are ``leaf_value[j]`` for classes
    ``leaf_class[j]``, ``j`` in ``leaf_start[r]:leaf_start[r + 1]``.
    """

    feature: np.ndarray
    threshold: np.ndarray
    children: np.ndarray
    nan_left: np.ndarray
    roots: np.ndarray
    depth: np.ndarray
    leaf_row: np.ndarray
    leaf_start: np.ndarray
    leaf_class: np.ndarray
    leaf_value: np.ndarray
    n_features: int
    n_classes: int

    @classmethod
    def from_sklearn(cls, forest) -> FlatForest:
        """From a fitted ``RandomForestClassifier`` (one output)."""
        if getattr(forest, "n_outputs_", 1) != 1:
            raise ValueError("FlatForest: only single-output forests")
        n_classes = int(forest.n_classes_)
        parts = {k: [] for k in ("feature", "threshold", "children", "nan_left", "leaf_row", "values")}
        roots, offset, n_leaves = [], 0, 0
        for est in forest.estimators_:
            t = est.tree_
            left, right = t.children_left, t.children_right
            leaf = left == -1
            own = np.arange(t.node_count) + offset
            parts["feature"].append(np.where(leaf, 0, t.feature))
            parts["threshold"].append(t.threshold)
            parts["children"].append(np.stack([np.where(leaf, own, left + offset),
                                               np.where(leaf, own, right + offset)], axis=1))
            parts["nan_left"].append(t.missing_go_to_left)
            rows = np.full(t.node_count, -1, dtype=np.int64)
            rows[leaf] = n_leaves + np.arange(int(leaf.sum()))
            parts["leaf_row"].append(rows)
            parts["values"].append(t.value[leaf, 0, :n_classes])
            roots.append(offset)
            offset += t.node_count
            n_leaves += int(leaf.sum())
        cat = {k: np.concatenate(v) for k, v in parts.items()}
        if offset >= 2**31 or n_leaves >= 2**31:
            raise ValueError("FlatForest: more than 2**31 nodes")
        children = np.ascontiguousarray(cat["children"], dtype=np.int64)
        own = np.arange(offset)
        inner = children[:, 0] != own
        sizes = np.diff(np.append(roots, offset))
        tree_end = np.repeat(np.asarray(roots) + sizes, sizes)   # children must stay inside their own tree
        n_features = int(forest.n_features_in_)
        # The kernel does not bounds-check: every walk must stay inside the table and end.
        if (inner & ((children.min(1) <= own) | (children.max(1) >= tree_end))).any() or \
                (inner & ((cat["feature"] < 0) | (cat["feature"] >= n_features))).any():
            raise ValueError("FlatForest: a tree's node table is inconsistent (child or feature out of range)")
        roots = np.asarray(roots, dtype=np.int64)
        thr = cat["threshold"].astype(np.float64)
        with np.errstate(over="ignore"):
            t32 = thr.astype(np.float32)
        up = t32.astype(np.float64) > thr
        t32[up] = np.nextafter(t32[up], np.float32(-np.inf))     # round down: x <= t32 iff x <= thr
        values = np.asarray(cat["values"], dtype=np.float64)
        nz = values != 0
        leaf_start = np.zeros(len(values) + 1, dtype=np.int64)
        np.cumsum(nz.sum(axis=1), out=leaf_start[1:])
        leaf_idx, leaf_cls = np.nonzero(nz)                       # row-major: per leaf, classes ascending
        return cls(
            feature=cat["feature"].astype(np.int32), threshold=t32, children=children.astype(np.int32),
            nan_left=cat["nan_left"].astype(np.uint8), roots=roots, depth=_kernel()[1](children, roots, offset),
            leaf_row=cat["leaf_row"].astype(np.int32), leaf_start=leaf_start, leaf_class=leaf_cls.astype(np.int32),
            leaf_value=np.ascontiguousarray(values[leaf_idx, leaf_cls]), n_features=n_features, n_classes=n_classes,
        )

    @property
    def n_trees(self) -> int:
        return int(len(self.roots))

    @property
    def nbytes(self) -> int:
        return sum(getattr(self, k).nbytes for k in ("feature", "threshold", "children", "nan_left", "roots", "depth",
                                                     "leaf_row", "leaf_start", "leaf_class", "leaf_value"))

    def predict_proba(self, X) -> np.ndarray:
        """(n, n_features) -> (n, n_classes) float64: the mean of the trees' leaf class distributions."""
        X = np.ascontiguousarray(X, dtype=np.float32)
        if X.ndim != 2 or X.shape[1] != self.n_features:
            raise ValueError(f"X: expected (n, {self.n_features}), got {X.shape}")
        out = np.zeros((X.shape[0], self.n_classes), dtype=np.float64)
        _kernel()[0](X, self.feature, self.threshold, self.children, self.nan_left, self.roots, self.depth,
                     self.leaf_row, self.leaf_start, self.leaf_class, self.leaf_value, out, BLOCK)
        out /= self.n_trees
        return out
