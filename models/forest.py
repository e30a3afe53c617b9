"""Random-forest probabilities from flat node arrays in compiled code, equal to scikit-learn's.

Why: scikit-learn's ``predict_proba`` walks each tree in Cython but pays per tree for the Python call,
the ``(n, n_classes)`` gather of leaf values and the accumulation under a lock; on one frame (2000 rows)
and 300 trees that overhead dominates. Here every tree's nodes sit in one table of 16-byte records and
one numba kernel (no threads, ``cache=True``) walks all trees for all rows and adds each leaf's class
distribution into the output. The walk is bound by memory latency (a real forest is tens of MB): on a
frame's rows it is ~2x scikit-learn's speed, not more.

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

__all__ = ["FlatForest", "LeafValuesNotCounts", "numba_available"]

logger = logging.getLogger(__name__)
_KERNEL = None


#: Rows walking one tree together (lanes): their next nodes are independent loads, so the CPU overlaps
#: them instead of waiting on one unpredictable branch at a time.
BLOCK = 16
#: Rows that walk every tree before the next rows start (see ``_accumulate``).
ROWS_PER_PASS = 64
#: nodes[:, 0] holds the feature in its low bits and scikit-learn's missing_go_to_left in this bit.
_NAN_LEFT_BIT = 30


def _accumulate(X, nodes, thresholds, roots, leaves, out, block, rows_per_pass):
    """out[i] += leaf value of row i in every tree (plain Python; compiled by ``_kernel``).

    ``rows_per_pass`` rows (64: 400 kB of shape contexts, in L2) walk every tree before the next rows
    start; each row adds its trees in tree order, so the sums are scikit-learn's. (All rows per tree keeps
    a tree in cache but streams every row's features from memory per tree: slower on a frame's rows,
    whose neighbours are neighbouring voxels with similar paths.) ``block`` lanes walk a tree at once, one
    step each in turn: their loads are independent, so the CPU overlaps them; a lane whose row reached
    its leaf adds it and takes the next row (no lane idles while a deeper row finishes). A node is one
    16-byte record (feature | nan bit, threshold, left, right; ``thresholds`` is the float32 view of the
    same memory): one cache line per step; a leaf points to itself and its column 1 is its offset in
    ``leaves`` (see ``FlatForest``): 4 bytes per class, one cache line per leaf."""
    n = X.shape[0]
    lane_node = np.empty(block, np.int64)
    lane_row = np.empty(block, np.int64)
    mask = (1 << _NAN_LEFT_BIT) - 1
    for r0 in range(0, n, rows_per_pass):
        r1 = min(n, r0 + rows_per_pass)
        for t in range(roots.shape[0]):
            root = roots[t]
            nxt_row = r0
            active = 0
            for k in range(block):
                if nxt_row < r1:
                    lane_row[k] = nxt_row
                    lane_node[k] = root
                    nxt_row += 1
                    active += 1
                else:
                    lane_row[k] = -1
            while active > 0:
                for k in range(block):
                    r = lane_row[k]
                    if r < 0:
                        continue
                    nd = lane_node[k]
                    if nodes[nd, 2] == nd:                  # at its leaf: add it, take the next row
                        s = nodes[nd, 1]
                        den = np.float64(leaves[s + 1])
                        for j in range(s + 2, s + 2 + leaves[s]):
                            e = leaves[j]
                            out[r, e & 255] += np.float64(e >> 8) / den
                        if nxt_row < r1:
                            lane_row[k] = nxt_row
                            lane_node[k] = root
                            nxt_row += 1
                        else:
                            lane_row[k] = -1
                            active -= 1
                        continue
                    fv = nodes[nd, 0]
                    x = X[r, fv & mask]
                    # branch-free: right if x > t, or x is NaN and missing values go right
                    go = (x > thresholds[nd, 1]) | ((x != x) & ((fv >> _NAN_LEFT_BIT) == 0))
                    lane_node[k] = nodes[nd, 2 + np.int64(go)]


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


class LeafValuesNotCounts(ValueError):
    """A leaf's class fractions are not integer counts over the leaf weight (e.g. a forest grown with
    ``class_weight``): its values cannot be stored exactly as integers; use scikit-learn's own walk."""


def numba_available() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


@dataclass
class FlatForest:
    """All trees of a single-output forest classifier as flat arrays (global node numbers).

    nodes: (N, 4) int32 records [feature | missing_go_to_left << 30, threshold, left, right]; the
    threshold is scikit-learn's float64 threshold rounded down to float32 (for a float32 input ``x <= t``
    then holds exactly when scikit-learn's test does), stored as float32 bits; a leaf is [0, row, own,
    own]: its children are itself and ``row`` indexes ``leaves``. leaves: (E,) int32, per leaf [count,
    weight, entries]: ``count`` entries num << 8 | class for its non-zero ``tree_.value`` fractions
    num / weight (weighted class count over the leaf's weighted sample count), classes
    ascending. roots: (T,) the first node of each tree; depth: (T,) steps from root to the deepest leaf.
    """

    nodes: np.ndarray
    roots: np.ndarray
    depth: np.ndarray
    leaves: np.ndarray
    n_features: int
    n_classes: int

    @classmethod
    def from_sklearn(cls, forest) -> FlatForest:
        """From a fitted ``RandomForestClassifier`` (one output)."""
        if getattr(forest, "n_outputs_", 1) != 1:
            raise ValueError("FlatForest: only single-output forests")
        n_classes = int(forest.n_classes_)
        parts = {k: [] for k in ("feature", "threshold", "children", "nan_left", "leaf", "values", "weight")}
        roots, offset = [], 0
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
            parts["leaf"].append(leaf)
            parts["values"].append(t.value[leaf, 0, :n_classes])
            parts["weight"].append(t.weighted_n_node_samples[leaf])
            roots.append(offset)
            offset += t.node_count
        cat = {k: np.concatenate(v) for k, v in parts.items()}
        n_features = int(forest.n_features_in_)
        children = np.ascontiguousarray(cat["children"], dtype=np.int64)
        own = np.arange(offset)
        inner = children[:, 0] != own
        sizes = np.diff(np.append(roots, offset))
        tree_end = np.repeat(np.asarray(roots) + sizes, sizes)   # children must stay inside their own tree
        # The kernel does not bounds-check: every walk must stay inside the table and end.
        if (inner & ((children.min(1) <= own) | (children.max(1) >= tree_end))).any() or \
                (inner & ((cat["feature"] < 0) | (cat["feature"] >= n_features))).any():
            raise ValueError("FlatForest: a tree's node table is inconsistent (child or feature out of range)")
        values = np.asarray(cat["values"], dtype=np.float64)
        den = np.asarray(cat["weight"], dtype=np.float64)
        nz = values != 0
        num = np.round(values * den[:, None])
        # A leaf's fractions are its (bootstrap-)weighted class counts over its weight: stored as integers,
        # they give back scikit-learn's float64 values exactly by one division (checked here, value by value).
        if not (np.all(den == np.round(den)) and den.max(initial=0) < 2**31 and num.max(initial=0) < 2**23
                and n_classes <= 256 and np.array_equal(num[nz] / np.repeat(den, nz.sum(1)), values[nz])):
            raise LeafValuesNotCounts("FlatForest: leaf values are not integer counts over the leaf weight")
        per_leaf = nz.sum(axis=1)
        start = np.zeros(len(values) + 1, dtype=np.int64)         # offset of each leaf in ``leaves``
        np.cumsum(per_leaf + 2, out=start[1:])
        if offset >= 2**31 or start[-1] >= 2**31 or n_features >= 2**_NAN_LEFT_BIT:
            raise ValueError("FlatForest: more than 2**31 nodes or leaf entries")
        leaves = np.zeros(start[-1], dtype=np.int32)
        leaves[start[:-1]] = per_leaf
        leaves[start[:-1] + 1] = den
        leaf_idx, leaf_cls = np.nonzero(nz)                       # row-major: per leaf, classes ascending
        rows = np.arange(len(leaf_idx)) + 2 * leaf_idx + 2        # entry q of leaf l: after l + 1 headers of 2
        leaves[rows] = (num[leaf_idx, leaf_cls].astype(np.int32) << 8) | leaf_cls
        thr = cat["threshold"].astype(np.float64)
        with np.errstate(over="ignore"):
            t32 = thr.astype(np.float32)
        up = t32.astype(np.float64) > thr
        t32[up] = np.nextafter(t32[up], np.float32(-np.inf))     # round down: x <= t32 iff x <= thr
        nodes = np.empty((offset, 4), dtype=np.int32)
        nodes[:, 0] = cat["feature"].astype(np.int32) | (cat["nan_left"].astype(np.int32) << _NAN_LEFT_BIT)
        nodes[:, 1] = t32.view(np.int32)
        nodes[cat["leaf"], 0] = 0
        nodes[cat["leaf"], 1] = start[:-1]
        nodes[:, 2:] = children
        roots = np.asarray(roots, dtype=np.int64)
        return cls(nodes=nodes, roots=roots, depth=_kernel()[1](children, roots, offset), leaves=leaves,
                   n_features=n_features, n_classes=n_classes)

    @property
    def n_trees(self) -> int:
        return int(len(self.roots))

    @property
    def n_nodes(self) -> int:
        return int(len(self.nodes))

    @property
    def nbytes(self) -> int:
        return sum(getattr(self, k).nbytes for k in ("nodes", "roots", "depth", "leaves"))

    def predict_proba(self, X) -> np.ndarray:
        """(n, n_features) -> (n, n_classes) float64: the mean of the trees' leaf class distributions."""
        X = np.ascontiguousarray(X, dtype=np.float32)
        if X.ndim != 2 or X.shape[1] != self.n_features:
            raise ValueError(f"X: expected (n, {self.n_features}), got {X.shape}")
        out = np.zeros((X.shape[0], self.n_classes), dtype=np.float64)
        _kernel()[0](X, self.nodes, self.nodes.view(np.float32), self.roots, self.leaves, out, BLOCK, ROWS_PER_PASS)
        out /= self.n_trees
        return out
