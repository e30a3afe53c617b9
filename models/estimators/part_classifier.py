"""Per-voxel body-part classifier over the 3D shape context: random forest or calibrated linear SVMs.

One estimator wraps the fitted classifier together with what inference needs to use it: the scaler
(SVM only; trees are scale-invariant), the ``DescriptorConfig`` the shape contexts were computed with
(so the runtime describes voxels exactly as at training time), and the part names. Probabilities always
have 31 columns in ``models.body.parts.PARTS`` order, even when a part never occurred in training, so
downstream code can index parts by number without looking at ``classes_``.

The forest's probabilities come from ``models.estimators.forest.FlatForest`` (all trees as flat arrays, one compiled
walk), which equals scikit-learn's ``predict_proba`` and is several times faster on one frame; it is
built from the fitted trees on first use and is not part of the saved state. The prediction and the load
checks are ``models.estimators.predictors.PartModel`` (no scikit-learn: what the pose runtime loads), which
``PartClassifier`` subclasses with the fitting.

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
from models.estimators.predictors import PartModel, part_centres

__all__ = ["PartClassifier", "part_centres", "tempered_class_weight", "RF_DEFAULTS"]

#: The paper's forest: 300 trees, 10 features tried per node, depth 20.
RF_DEFAULTS = {"n_estimators": 300, "max_features": 10, "max_depth": 20}


class PartClassifier(ClassifierMixin, BaseEstimator, PartModel):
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

    def _class_weight_power(self, params: dict | None = None):
        """The forest's tempered-weight power when ``class_weight`` of ``params`` (default ``rf_params``) is a
        number, else None."""
        cw = ((self.rf_params if params is None else params) or {}).get("class_weight")
        return float(cw) if isinstance(cw, numbers.Real) and not isinstance(cw, bool) else None

    def _make(self, overrides: dict | None = None):
        if self.kind == "rf":
            from sklearn.ensemble import RandomForestClassifier

            params = dict(RF_DEFAULTS)
            params.update(self.rf_params or {})
            params.update(overrides or {})
            if self._class_weight_power(params) is not None:  # applied as sample weights in _fit_forest
                params.pop("class_weight")
            return RandomForestClassifier(random_state=self.random_state, n_jobs=self.n_jobs, **params)
        if self.kind == "svm":
            from models.estimators.calibrated_svm import OneVsRestCalibratedSVM

            params = {"random_state": self.random_state}
            params.update(self.svm_params or {})
            return OneVsRestCalibratedSVM(classes=np.arange(N_PARTS), **params)
        raise ValueError(f"kind={self.kind!r}: expected 'rf' or 'svm'")

    def fit(self, X, y, voxel_features=None):
        """X: (n, 1600) shape contexts (any float dtype); y: (n,) part indices 0..30. Returns self.
        voxel_features: the ``VoxelFeatureConfig`` (or its dict) of columns appended to X
        (``models.descriptors.voxel_features.part_inputs``), kept as ``voxel_features_`` for the runtime; a fit
        argument, not a parameter, so model files saved without it load unchanged."""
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
        from models.descriptors.voxel_features import VoxelFeatureConfig

        fcfg = voxel_features
        if isinstance(fcfg, dict):
            fcfg = VoxelFeatureConfig.from_dict(fcfg)
        width = cfg.sc_dim + (0 if fcfg is None else fcfg.dim)
        if X.shape[1] != width:
            raise ValueError(f"X has {X.shape[1]} features, descriptor config gives {width}"
                             + ("" if fcfg is None else " with the voxel features"))
        if fcfg is not None and self.kind != "rf":
            raise ValueError("voxel_features: only the forest takes them (the SVMs' bound assumes shape contexts)")
        self.voxel_features_ = None if fcfg is None else fcfg.to_dict()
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
        self.context_ = self.context_config_ = None
        self.__dict__.pop("_flat_forest", None)
        self.__dict__.pop("_flat_context", None)
        return self

    def fit_context(self, F, y, config, params: dict | None = None):
        """The context stage (``predict_parts``): a forest on ``F`` (n, config.dim) rows of
        ``models.descriptors.part_context.context_features`` and their labels y (n,), grown as the first
        stage is (``rf_params`` updated by ``params``). F's first-stage probabilities must come from forests
        that did not see the frame (out of fold), or the stage learns to trust labels better than the
        runtime's. Returns self."""
        from models.descriptors.part_context import ContextConfig
        from models.descriptors.voxel_features import feature_config_of

        check_is_fitted(self, "estimator_")
        if self.kind != "rf":
            raise ValueError("fit_context: only the forest has a context stage")
        cfg = config if isinstance(config, ContextConfig) else ContextConfig.from_dict(dict(config))
        fcfg = feature_config_of(self)
        F = np.asarray(F, dtype=np.float32)
        y = np.asarray(y).astype(np.int64)
        width = cfg.dim(N_PARTS, 0 if fcfg is None else fcfg.n_features)
        if F.ndim != 2 or F.shape[1] != width or len(y) != len(F):
            raise ValueError(f"fit_context: expected ({len(y)}, {width}) context rows, got {F.shape}")
        self.context_ = self._fit_forest(F, y, overrides=params)
        self.context_config_ = cfg.to_dict()
        self.__dict__.pop("_flat_context", None)
        return self

    def _fit_forest(self, X, y, batch: int = 25, overrides: dict | None = None):
        """The forest (``rf_params`` updated by ``overrides``) grown ``batch`` trees at a time (warm start) so
        a progress bar can follow it; scikit-learn replays the random state, so the trees equal those of one
        single fit."""
        from models.progress import progress

        est = self._make(overrides)
        n = int(est.n_estimators)
        est.set_params(warm_start=True)
        params = {**(self.rf_params or {}), **(overrides or {})}
        power = self._class_weight_power(params)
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

    def _types(self) -> dict:
        from sklearn.ensemble import RandomForestClassifier

        from models.estimators.calibrated_svm import OneVsRestCalibratedSVM

        return {"rf": RandomForestClassifier, "svm": OneVsRestCalibratedSVM, "scaler": StandardScaler}

    def predict_proba(self, X) -> np.ndarray:
        """(n, 1600) -> (n, 31) float64 probabilities, columns in ``PARTS`` order, rows sum to 1
        (``PartModel.predict_proba``)."""
        check_is_fitted(self, "estimator_")
        return super().predict_proba(X)


def tempered_class_weight(y, power: float) -> dict:
    """``{class: w_c}`` with ``w_c = (n_c / mean n)^-power``: 0 = unweighted, 1 = scikit-learn's "balanced".

    Why not "balanced_subsample": the forest is grown in warm-start batches, for which scikit-learn warns
    on the string presets. ``PartClassifier`` passes these as sample weights (the same trees as
    ``class_weight=<this dict>``), which keeps the forest's saved parameters JSON-serialisable.
    """
    cls, n = np.unique(np.asarray(y), return_counts=True)
    w = (n / n.mean()) ** -float(power)
    return {int(c): float(v) for c, v in zip(cls, w, strict=True)}
