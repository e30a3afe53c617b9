"""Per-voxel body-part classifier over the 3D shape context: random forest or calibrated linear SVMs.

One estimator wraps the fitted classifier together with what inference needs to use it: the scaler
(SVM only; trees are scale-invariant), the ``DescriptorConfig`` the shape contexts were computed with
(so the runtime describes voxels exactly as at training time), and the part names. Probabilities always
have 31 columns in ``models.body.parts.PARTS`` order, even when a part never occurred in training, so
downstream code can index parts by number without looking at ``classes_``.

The forest's probabilities come from ``models.estimators.forest.FlatForest`` (all trees as flat arrays, one compiled
walk), which equals scikit-learn's ``predict_proba`` and is several times faster on one frame; it is
built from the fitted trees on first use and is not part of the saved state.

A loaded classifier is checked against what ``predict_proba`` does with it (``_check_loaded``, run by
``models.store.serialize``): the runtime describes voxels with ``descriptor_config``, so that config's
width is the input width every tree, the scaler and the SVMs must have, and no split may read past it;
``kind`` decides which walk runs, so it must name the estimator actually held.
"""

from __future__ import annotations

import numbers

import numpy as np
from sklearn.base import BaseEstimator, ClassifierMixin
from sklearn.preprocessing import StandardScaler
from sklearn.utils.validation import check_is_fitted

from models.body.parts import N_PARTS, PARTS
from models.descriptors.shape_context import DescriptorConfig

__all__ = ["PartClassifier", "part_centres", "tempered_class_weight", "RF_DEFAULTS"]

#: The paper's forest: 300 trees, 10 features tried per node, depth 20.
RF_DEFAULTS = {"n_estimators": 300, "max_features": 10, "max_depth": 20}


class PartClassifier(ClassifierMixin, BaseEstimator):
    """Shape contexts (n, 1600) -> part probabilities (n, 31).

    Parameters
    ----------
    kind : {"rf", "svm"}
        "rf": scikit-learn RandomForestClassifier (``RF_DEFAULTS`` updated by ``rf_params``; there a
        number ``class_weight`` = a is the tempered weighting ``tempered_class_weight(y, a)``);
        "svm": ``models.estimators.calibrated_svm.OneVsRestCalibratedSVM`` on inputs scaled to unit variance
        (not centred, so they stay sparse) (``svm_params``).
    descriptor_config : DescriptorConfig, dict or None
        Settings the training shape contexts were computed with (default: ``DescriptorConfig()``).
    random_state : int or None; n_jobs : int or None (forest only).
    """

    def __init__(self, kind="rf", rf_params=None, svm_params=None, descriptor_config=None, random_state=0,
                 n_jobs=None):
        self.kind = kind
        self.rf_params = rf_params
        self.svm_params = svm_params
        self.descriptor_config = descriptor_config
        self.random_state = random_state
        self.n_jobs = n_jobs

    def _class_weight_power(self):
        """The forest's tempered-weight power when ``rf_params["class_weight"]`` is a number, else None."""
        cw = (self.rf_params or {}).get("class_weight")
        return float(cw) if isinstance(cw, numbers.Real) and not isinstance(cw, bool) else None

    def _make(self):
        if self.kind == "rf":
            from sklearn.ensemble import RandomForestClassifier

            params = dict(RF_DEFAULTS)
            params.update(self.rf_params or {})
            if self._class_weight_power() is not None:  # applied as sample weights in _fit_forest
                params.pop("class_weight")
            return RandomForestClassifier(random_state=self.random_state, n_jobs=self.n_jobs, **params)
        if self.kind == "svm":
            from models.estimators.calibrated_svm import OneVsRestCalibratedSVM

            params = {"random_state": self.random_state}
            params.update(self.svm_params or {})
            return OneVsRestCalibratedSVM(classes=np.arange(N_PARTS), **params)
        raise ValueError(f"kind={self.kind!r}: expected 'rf' or 'svm'")

    def fit(self, X, y):
        """X: (n, 1600) shape contexts (any float dtype); y: (n,) part indices 0..30. Returns self."""
        y = np.asarray(y).astype(np.int64)
        if y.ndim != 1 or len(y) != len(X):
            raise ValueError(f"y: expected ({len(X)},) part indices, got shape {y.shape}")
        if y.min() < 0 or y.max() >= N_PARTS:
            raise ValueError(f"y: part indices must be in 0..{N_PARTS - 1}, got {y.min()}..{y.max()}")
        cfg = self.descriptor_config
        if cfg is None:
            cfg = DescriptorConfig()
        elif isinstance(cfg, dict):
            cfg = DescriptorConfig.from_dict(cfg)
        X = np.asarray(X, dtype=np.float32)
        if X.shape[1] != cfg.sc_dim:
            raise ValueError(f"X has {X.shape[1]} features, descriptor config gives {cfg.sc_dim}")
        self.descriptor_config_ = cfg
        self.part_names_ = tuple(PARTS)
        self.classes_ = np.arange(N_PARTS)
        self.n_features_in_ = X.shape[1]
        self.scaler_ = None
        if self.kind == "svm":
            # Scaled, not centred: centring would make the mostly-zero shape contexts dense, and
            # liblinear's cost per pass is the number of non-zeros (the bias absorbs the offset).
            from scipy import sparse

            self.scaler_ = StandardScaler(with_mean=False).fit(X)
            X = self.scaler_.transform(X).astype(np.float32)
            if np.count_nonzero(X) < 0.5 * X.size:
                X = sparse.csr_matrix(X)
        self.estimator_ = self._fit_forest(X, y) if self.kind == "rf" else self._make().fit(X, y)
        self.__dict__.pop("_flat_forest", None)
        return self

    def _fit_forest(self, X, y, batch: int = 25):
        """The forest grown ``batch`` trees at a time (warm start) so a progress bar can follow it;
        scikit-learn replays the random state, so the trees equal those of one single fit."""
        from models.progress import progress

        est = self._make()
        n = int(est.n_estimators)
        est.set_params(warm_start=True)
        power = self._class_weight_power()
        sw = None
        if power is not None:  # what class_weight=<dict> does inside the forest, kept out of its params
            w = tempered_class_weight(y, power)
            lut = np.zeros(int(y.max()) + 1)
            lut[list(w)] = list(w.values())
            sw = lut[y]
        with progress(total=n, desc="fit forest", unit="tree") as bar:
            for k in range(min(batch, n), n + batch, batch):
                est.set_params(n_estimators=min(k, n))
                est.fit(X, y, sample_weight=sw)
                bar.update(len(est.estimators_) - bar.n)
                if k >= n:
                    break
        return est.set_params(warm_start=False)

    def __getstate__(self):
        state = super().__getstate__()
        state.pop("_flat_forest", None)  # rebuilt from estimator_ on first use
        return state

    def _check_loaded(self) -> None:
        """Raise ValueError (message starting with the attribute) unless this rebuilt classifier is one
        ``predict_proba`` and the pose runtime use as trained: see the module docstring."""
        from sklearn.ensemble import RandomForestClassifier

        from models.estimators.calibrated_svm import OneVsRestCalibratedSVM
        from models.store.checks import brief, expect_array, expect_int, expect_type

        kinds = {"rf": "RandomForestClassifier", "svm": "OneVsRestCalibratedSVM"}
        if not isinstance(self.kind, str) or self.kind not in kinds:
            raise ValueError(f"kind: {brief(self.kind)}, expected 'rf' or 'svm'")
        cfg = expect_type(self.descriptor_config_, "descriptor_config_", DescriptorConfig)
        param = self.descriptor_config
        expect_type(param, "descriptor_config", (type(None), dict, DescriptorConfig))
        given = DescriptorConfig() if param is None else param
        if isinstance(given, dict):
            given = DescriptorConfig.from_dict(given)
        if given != cfg:
            a, b = given.to_dict(), cfg.to_dict()
            diff = ", ".join(f"{k} {a[k]!r} (fitted: {b[k]!r})" for k in a if a[k] != b[k])
            raise ValueError(f"descriptor_config: {diff} differs from descriptor_config_, the one the classifier was "
                             "fitted with")
        width = cfg.sc_dim
        if expect_int(self.n_features_in_, "n_features_in_", 1) != width:
            raise ValueError(f"n_features_in_: {self.n_features_in_}, the descriptor config gives {width}")
        if np.asarray(expect_array(self.classes_, "classes_", (N_PARTS,), "iu")).tolist() != list(range(N_PARTS)):
            raise ValueError(f"classes_: expected 0..{N_PARTS - 1}")
        if self.part_names_ != tuple(PARTS):
            raise ValueError(f"part_names_: expected the {N_PARTS} names of models.body.parts.PARTS")
        est = self.estimator_
        want = RandomForestClassifier if self.kind == "rf" else OneVsRestCalibratedSVM
        if not isinstance(est, want):
            raise ValueError(f"estimator_: kind {self.kind!r} holds a {kinds[self.kind]}, got a {type(est).__name__}")
        if expect_int(est.n_features_in_, "estimator_.n_features_in_", 1) != width:
            raise ValueError(f"estimator_.n_features_in_: {est.n_features_in_}, the input width is {width}")
        cls = expect_array(est.classes_, "estimator_.classes_", (None,), "iu")
        if len(cls) == 0 or cls.min() < 0 or cls.max() >= N_PARTS or (np.diff(cls) <= 0).any():
            raise ValueError(f"estimator_.classes_: expected increasing part indices in 0..{N_PARTS - 1}")
        if self.kind == "rf":
            if self.scaler_ is not None:
                raise ValueError("scaler_: a forest is scale-invariant and takes no scaler")
            for i, t in enumerate(est.estimators_):
                tree = t.tree_
                feature = tree.feature[tree.children_left != -1]
                if tree.n_features != width or (feature.size and (feature.min() < 0 or feature.max() >= width)):
                    raise ValueError(f"estimator_.estimators_[{i}].tree_: splits on features up to "
                                     f"{feature.max(initial=0)} of {tree.n_features}, the input width is {width}")
        else:
            scaler = expect_type(self.scaler_, "scaler_", StandardScaler)
            if scaler.n_features_in_ != width:
                raise ValueError(f"scaler_.n_features_in_: {scaler.n_features_in_}, the input width is {width}")
            if scaler.with_mean or scaler.scale_ is None:
                raise ValueError("scaler_: expected scaling without centring (with_mean=False, with_std=True)")
            # A shape context row is >= 0 and sums to 1, so |w . x / scale| <= max |w / scale|: finite
            # decisions and calibrated logits for every input the runtime can feed, or the model is refused.
            with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
                scaled_max = 1.0 / scaler.scale_
                bound = np.abs(est.coef_ * scaled_max).max(axis=1) + np.abs(est.intercept_)
                cal = est.calibration_[est.present_]
                logit = np.abs(cal[:, 0]) * bound[est.present_] + np.abs(cal[:, 1])
                ok = (np.isfinite(scaled_max.astype(np.float32)).all() and np.isfinite(bound).all()
                      and (est.present_.sum() == 1 or np.isfinite(logit).all()))
            if not ok:
                raise ValueError("estimator_.coef_: with scaler_.scale_ and calibration_, decisions on shape contexts "
                                 "(rows >= 0 summing to 1) would overflow")

    def _forest(self):
        """The FlatForest of a fitted forest, or None (SVM, or leaves that are not counts: scikit-learn's walk)."""
        if self.kind != "rf":
            return None
        flat = self.__dict__.get("_flat_forest")
        if flat is None:
            from models.estimators.forest import FlatForest, LeafValuesNotCounts

            try:
                flat = self._flat_forest = FlatForest.from_sklearn(self.estimator_)
            except LeafValuesNotCounts:
                return None
        return flat

    def _transform(self, X):
        X = np.asarray(X, dtype=np.float32)
        if X.ndim != 2 or X.shape[1] != self.n_features_in_:
            raise ValueError(f"X: expected (n, {self.n_features_in_}) shape contexts, got {X.shape}")
        return X if self.scaler_ is None else self.scaler_.transform(X).astype(np.float32)

    def predict_proba(self, X) -> np.ndarray:
        """(n, 1600) -> (n, 31) float64 probabilities, columns in ``PARTS`` order, rows sum to 1."""
        check_is_fitted(self, "estimator_")
        forest = self._forest()
        X = self._transform(X)
        p = self.estimator_.predict_proba(X) if forest is None else forest.predict_proba(X)
        cls = np.asarray(self.estimator_.classes_).astype(np.int64)
        out = np.zeros((len(p), N_PARTS))
        out[:, cls] = p
        s = out.sum(axis=1, keepdims=True)
        return out / np.where(s > 0, s, 1.0)

    def predict(self, X) -> np.ndarray:
        """(n,) int64 part indices (argmax of ``predict_proba``)."""
        return np.argmax(self.predict_proba(X), axis=1)

    def part_centres(self, points, proba, k: int = 5) -> np.ndarray:
        """See ``part_centres``."""
        return part_centres(points, proba, k=k)


def tempered_class_weight(y, power: float) -> dict:
    """``{class: w_c}`` with ``w_c = (n_c / mean n)^-power``: 0 = unweighted, 1 = scikit-learn's "balanced".

    Why not "balanced_subsample": the forest is grown in warm-start batches, for which scikit-learn warns
    on the string presets. ``PartClassifier`` passes these as sample weights (the same trees as
    ``class_weight=<this dict>``), which keeps the forest's saved parameters JSON-serialisable.
    """
    cls, n = np.unique(np.asarray(y), return_counts=True)
    w = (n / n.mean()) ** -float(power)
    return {int(c): float(v) for c, v in zip(cls, w, strict=True)}


def part_centres(points, proba, k: int = 5) -> np.ndarray:
    """(31, 3) part centres from voxel centres ``points`` (n, 3) and ``proba`` (n, 31).

    A part that is the argmax of some voxels: probability-weighted mean of those voxels. A part that
    wins no voxel (small parts often lose everywhere): weighted mean of its top ``k`` voxels by
    probability (DESIGN: K = 5), so every part still gets a centre for the skeleton fit.
    """
    pts = np.asarray(points, dtype=np.float64)
    p = np.asarray(proba, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or p.shape != (len(pts), N_PARTS):
        raise ValueError(f"points (n, 3) and proba (n, {N_PARTS}) expected, got {pts.shape} and {p.shape}")
    if len(pts) == 0:
        raise ValueError("no voxels")
    lab = np.argmax(p, axis=1)
    out = np.empty((N_PARTS, 3))
    for j in range(N_PARTS):
        idx = np.flatnonzero(lab == j)
        if idx.size == 0:
            kk = min(k, len(pts))
            idx = np.argpartition(-p[:, j], kk - 1)[:kk]
        w = p[idx, j]
        out[j] = pts[idx].mean(axis=0) if w.sum() <= 0 else (w[:, None] * pts[idx]).sum(axis=0) / w.sum()
    return out
