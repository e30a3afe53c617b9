"""Random-forest probabilities from one compact node table in compiled code, equal to scikit-learn's.

Why: scikit-learn's ``predict_proba`` walks each tree in Cython but pays per tree for the Python call,
the ``(n, n_classes)`` gather of leaf values and the accumulation under a lock; on one frame (2000 rows)
and 300 trees that overhead dominates. Here all trees sit in one table of 8-byte slots and one numba
kernel (no threads, ``cache=True``) walks all trees for all rows and adds each leaf's class distribution
into the output. The walk is bound by memory latency (a real forest is tens of MB), so the table is made
small and local: each tree in depth-first order (a node's left child is the next slot, only the offset of
the right child is stored) with every leaf's class counts inline after it (the leaf a walk ends on shares
the cache line of its parent half the time), and each of the 32 rows walking a tree together prefetches
its next node, so their cache misses overlap.

Same numbers: the kernel takes the same path through each tree (``x <= threshold`` on the float32 input
promoted to float64, NaN following ``missing_go_to_left``), adds the trees' leaf values in tree order and
divides by the number of trees, exactly as ``RandomForestClassifier.predict_proba`` does with
``n_jobs=1``; with more jobs scikit-learn adds trees in completion order, so it differs from itself (and
from this) in the last bit. numba is imported on first use; a forest whose leaves are not counts uses
its own walk (scikit-learn's, or ``models.estimators.predictors.ForestModel``'s numpy one).

Safety: ``from_sklearn`` refuses a forest whose walk would differ from scikit-learn's or leave the
table (children, features, ``missing_go_to_left``, thresholds, leaf weights and values are checked),
and the compiled walk checks every index it computes anyway, so even a table that is not one
``from_sklearn`` built (a forged ``FlatForest``) cannot make it read or write outside its arrays: such
walks are counted and ``predict_proba`` raises.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from models.store.serialize import compact_tree, round_down_f32

__all__ = ["FlatForest", "LeafValuesNotCounts"]

logger = logging.getLogger(__name__)
_KERNEL = None


#: Rows walking one tree together (lanes): their next nodes are independent loads, so the CPU overlaps
#: them instead of waiting on one unpredictable branch at a time.
BLOCK = 32
#: Rows that walk every tree before the next rows start (see ``_forest_kernels.forest_accumulate``).
ROWS_PER_PASS = 64


def _kernel():
    """(walk, layout, fill): ``_forest_kernels.forest_accumulate`` / ``forest_layout`` / ``forest_fill`` (built
    ahead of time, or numba's: ``models._jit.kernels``, on first use)."""
    global _KERNEL
    if _KERNEL is None:
        from models._jit import kernels

        forest_kernels = kernels("models.estimators._forest_kernels")
        _KERNEL = (forest_kernels.forest_accumulate, forest_kernels.forest_layout, forest_kernels.forest_fill)
    return _KERNEL


class LeafValuesNotCounts(ValueError):
    """A leaf's class fractions are not integer counts over the leaf weight (e.g. a forest grown with
    ``class_weight``): its values cannot be stored exactly as integers; use the forest's own walk."""


def _bits(n: int) -> int:
    """Bits to hold 0 .. n - 1 (at least 1)."""
    return max(1, int(n - 1).bit_length())


@dataclass
class FlatForest:
    """All trees of a single-output forest classifier in one table of 8-byte slots.

    table: (S, 2) int32. An inner node is [threshold, right offset << shift | missing_go_to_left <<
    (shift - 1) | feature]: the threshold is scikit-learn's float64 threshold rounded down to float32
    (for a float32 input ``x <= t`` then holds exactly when scikit-learn's test does) stored as float32
    bits, its left child is the next slot and its right child ``offset`` slots on. A leaf is [weight,
    count] (offset 0) followed by ``count`` entries in the next slots, num << cbits | class for its
    non-zero ``tree_.value`` fractions num / weight (weighted class count over the leaf's weighted sample
    count), classes ascending; entries are uint16 (4 per slot) unless a count needs more bits (``wide``:
    int32, 2 per slot). roots: (T,) the first slot of each tree; depth: (T,) steps from root to the
    deepest leaf.
    """

    table: np.ndarray
    roots: np.ndarray
    depth: np.ndarray
    n_features: int
    n_classes: int
    shift: int
    cbits: int
    wide: bool
    n_nodes: int

    @classmethod
    def from_sklearn(cls, forest) -> FlatForest:
        """From a fitted ``RandomForestClassifier`` or its predict-only ``ForestModel`` (one output). A forest
        loaded from a model file of compact trees is laid out from those arrays (``serialize.compact_tree``),
        the same table slot for slot without the per-leaf class fractions of every tree."""
        if getattr(forest, "n_outputs_", 1) != 1:
            raise ValueError("FlatForest: only single-output forests")
        n_classes = int(forest.n_classes_)
        n_features = int(forest.n_features_in_)
        specs = [compact_tree(est) for est in forest.estimators_]
        if specs and all(sp is not None and sp["n_classes"] == n_classes and sp["n_features"] == n_features
                         for sp in specs):
            return cls._from_compact(specs, n_features, n_classes)
        return cls._from_trees(forest, n_features, n_classes)

    @classmethod
    def _from_trees(cls, forest, n_features: int, n_classes: int) -> FlatForest:
        parts = {k: [] for k in ("feature", "threshold", "left", "right", "nan_left", "values", "weight")}
        roots, offset = [], 0
        for est in forest.estimators_:
            t = est.tree_
            left, right = t.children_left, t.children_right
            leaf = left == -1
            parts["feature"].append(np.where(leaf, 0, t.feature))
            parts["threshold"].append(t.threshold)
            parts["left"].append(np.where(leaf, -1, left + offset))
            parts["right"].append(np.where(leaf, -1, right + offset))
            parts["nan_left"].append(t.missing_go_to_left)
            parts["values"].append(t.value[leaf, 0, :n_classes])
            parts["weight"].append(t.weighted_n_node_samples[leaf])
            roots.append(offset)
            offset += t.node_count
        cat = {k: np.concatenate(v) for k, v in parts.items()}
        left = np.ascontiguousarray(cat["left"], dtype=np.int64)
        inner = left >= 0
        values = np.asarray(cat["values"], dtype=np.float64)
        den = np.asarray(cat["weight"], dtype=np.float64)
        # Values on which scikit-learn's walk and this one part: NaN thresholds, missing flags other than 0 / 1,
        # leaf weights <= 0 and negative or non-finite fractions.
        thr_in = np.asarray(cat["threshold"], dtype=np.float64)[inner]
        if ((cat["nan_left"][inner] > 1).any() or not np.isfinite(thr_in).all() or not np.isfinite(den).all()
                or (den <= 0).any() or not np.isfinite(values).all() or (values < 0).any()):
            raise ValueError("FlatForest: a tree's node table is inconsistent (missing_go_to_left not 0 or 1, a "
                             "threshold not finite, a leaf weight <= 0, or leaf fractions < 0)")
        nz = values != 0
        num = np.round(values * den[:, None])
        # A leaf's fractions are its (bootstrap-)weighted class counts over its weight: stored as integers,
        # they give back scikit-learn's float64 values exactly by one division (checked here, value by value).
        # (Counts sum to the weight: fractions that do not sum to 1, which scikit-learn renormalises, are not counts.)
        if not (np.all(den == np.round(den)) and np.array_equal(num[nz] / np.repeat(den, nz.sum(1)), values[nz])
                and np.array_equal(num.sum(axis=1), den)):
            raise LeafValuesNotCounts("FlatForest: leaf values are not integer counts over the leaf weight")
        leaf_idx, leaf_cls = np.nonzero(nz)                       # row-major: per leaf, classes ascending
        return cls._build(left, np.ascontiguousarray(cat["right"], dtype=np.int64), cat["feature"],
                          round_down_f32(cat["threshold"]), cat["nan_left"], np.asarray(roots, dtype=np.int64),
                          nz.sum(axis=1), leaf_cls.astype(np.int64),
                          num[leaf_idx, leaf_cls].astype(np.int64), den, n_features, n_classes)

    @classmethod
    def _from_compact(cls, specs: list[dict], n_features: int, n_classes: int) -> FlatForest:
        """From the compact encoding's arrays of every tree (``serialize.compact_tree``), filled into
        forest-wide arrays tree by tree (the default forest, 798k nodes: ~77 MB at the peak for a 10 MB table)."""
        sizes = [int(sp["node_count"]) for sp in specs]
        n_leaf = [int(len(sp["leaf_n"])) for sp in specs]
        n_ent = [int(len(sp["leaf_class"])) for sp in specs]
        N, L, E = sum(sizes), sum(n_leaf), sum(n_ent)
        left, right, feature = np.full(N, -1, np.int64), np.full(N, -1, np.int64), np.zeros(N, np.int64)
        t32, nan_left = np.zeros(N, np.float32), np.zeros(N, np.uint8)
        per_leaf, ecls, enum = np.empty(L, np.int64), np.empty(E, np.int64), np.empty(E, np.int64)
        roots = np.cumsum([0, *sizes[:-1]]).astype(np.int64)
        o = lo = eo = 0
        for sp, n, nl, ne in zip(specs, sizes, n_leaf, n_ent, strict=True):
            ii = np.flatnonzero(np.unpackbits(sp["leaf"], count=n) == 0)
            left[o + ii] = o + (ii + 1 if "left" not in sp else sp["left"])
            right[o + ii] = o + sp["right"].astype(np.int64)
            feature[o + ii] = sp["feature"]
            t32[o + ii] = sp["threshold"]
            nan_left[o:o + n] = np.unpackbits(sp["missing_go_to_left"], count=n)
            per_leaf[lo:lo + nl] = sp["leaf_n"]
            ecls[eo:eo + ne] = sp["leaf_class"]
            enum[eo:eo + ne] = sp["leaf_count"]
            o, lo, eo = o + n, lo + nl, eo + ne
        if (per_leaf <= 0).any() or (enum <= 0).any() or per_leaf.sum() != E:
            raise ValueError("FlatForest: a compact tree has a leaf without classes or a class count <= 0")
        den = np.add.reduceat(enum, np.cumsum(per_leaf) - per_leaf) if L else enum[:0]
        return cls._build(left, right, feature, t32, nan_left, roots, per_leaf, ecls, enum, den.astype(np.float64),
                          n_features, n_classes)

    @classmethod
    def _build(cls, left, right, feature, t32, nan_left, roots, per_leaf, entry_cls, entry_num, den,
               n_features: int, n_classes: int) -> FlatForest:
        """The table from every node's children (global indices, -1 at leaves), split feature, float32
        threshold and missing flag, the trees' first nodes, and per leaf (in node order) its weight and
        entries (class ascending, integer count)."""
        offset = len(left)
        leaf = left < 0
        if (int(leaf.sum()) != len(per_leaf) or len(den) != len(per_leaf) or int(per_leaf.sum()) != len(entry_num)
                or len(entry_cls) != len(entry_num)):
            raise ValueError("FlatForest: leaves and their entries do not match the node table")
        cbits = _bits(n_classes)
        if not (den.max(initial=0) < 2**31 and entry_num.max(initial=0) < 2**(31 - cbits)):
            raise LeafValuesNotCounts("FlatForest: leaf counts too large for the table's entries")
        wide = bool(entry_num.max(initial=0) >= 2**(16 - cbits))
        size = np.ones(offset, np.int64)                          # slots per node: a leaf and its entries
        size[leaf] += (per_leaf + (1 if wide else 3)) // (2 if wide else 4)
        pos, depth, n_slots = _kernel()[1](left, right, size, roots, offset)
        del size
        if n_slots < 0:
            raise ValueError("FlatForest: a tree's node table is inconsistent (a node with two parents)")
        if n_slots >= 2**31:
            raise ValueError("FlatForest: more than 2**31 slots")
        shift = max(_bits(n_features), _bits(n_classes + 1)) + 1
        table = np.zeros((n_slots, 2), dtype=np.int32)
        # The kernel writes inside the table whatever the arrays hold, but a walk must also be scikit-learn's:
        # children after their node inside its tree, split features inside the row, flags 0 / 1, finite thresholds.
        code = _kernel()[2](left, right, np.ascontiguousarray(feature, dtype=np.int64),
                            np.ascontiguousarray(t32, dtype=np.float32).view(np.int32),
                            np.ascontiguousarray(nan_left, dtype=np.uint8), roots, np.asarray(per_leaf, np.int64),
                            np.asarray(entry_cls, np.int64), np.asarray(entry_num, np.int64),
                            np.asarray(den, np.float64), pos, table, table.view(np.uint16).reshape(-1), shift, cbits,
                            wide, n_features)
        if code == 1:
            raise ValueError("FlatForest: a tree's node table is inconsistent (child or feature out of range, "
                             "missing_go_to_left not 0 or 1, or a threshold not finite)")
        if code:
            raise ValueError("FlatForest: a tree too large for its right offsets")
        return cls(table=table, roots=pos[roots], depth=depth, n_features=n_features, n_classes=n_classes,
                   shift=shift, cbits=cbits, wide=wide, n_nodes=int(offset))

    @property
    def n_trees(self) -> int:
        return int(len(self.roots))

    @property
    def nbytes(self) -> int:
        return sum(getattr(self, k).nbytes for k in ("table", "roots", "depth"))

    def predict_proba(self, X) -> np.ndarray:
        """(n, n_features) -> (n, n_classes) float64: the mean of the trees' leaf class distributions."""
        X = np.ascontiguousarray(X, dtype=np.float32)
        if X.ndim != 2 or X.shape[1] != self.n_features:
            raise ValueError(f"X: expected (n, {self.n_features}), got {X.shape}")
        t = np.ascontiguousarray(self.table)
        roots = np.ascontiguousarray(self.roots)
        if (t.dtype != np.int32 or t.ndim != 2 or t.shape[1] != 2 or roots.dtype != np.int64 or roots.ndim != 1
                or not 2 <= self.shift <= 32 or not 1 <= self.cbits <= 31 or self.n_classes < 1 or not len(roots)):
            raise ValueError("FlatForest: table, roots or bit widths are not ones from_sklearn builds")
        out = np.zeros((X.shape[0], self.n_classes), dtype=np.float64)
        bad = _kernel()[0](X, t.view(np.uint32).reshape(-1), t.view(np.float32).reshape(-1),
                           t.view(np.uint16).reshape(-1), t.reshape(-1), roots, out, BLOCK, ROWS_PER_PASS,
                           int(self.shift), int(self.cbits), bool(self.wide))
        if bad:
            raise ValueError(f"FlatForest: {bad} walks left the table (a split, node, leaf entry or class outside "
                             "it): not a table from_sklearn builds")
        out /= self.n_trees
        return out
