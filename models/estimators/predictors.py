"""The fitted models' predict maths, without scikit-learn: what inference runs.

Why apart: importing scikit-learn costs a process ~0.5 s of CPU on top of everything else a one-frame
``hullforge pose`` imports (``sklearn.utils`` brings ``scipy.stats``), for arithmetic that is a few lines of
numpy. So each model kind's prediction lives here once, on plain classes that hold the fitted attributes
under scikit-learn's names:

- ``Scaler``, ``PCAProjection``, ``LinearModel``, ``ForestModel`` / ``TreeModel``: the predict side of
  ``StandardScaler``, ``PCA``, ``Ridge`` and ``RandomForestClassifier`` / ``DecisionTreeClassifier``, the same
  operations in the same order (the tests compare them bit for bit with scikit-learn's);
- ``RVRModel``, ``OrientationModel``, ``CalibratedSVMModel``, ``PartModel``: the predict side of our own
  estimators, which subclass them (``RVR``, ``OrientationRegressor``, ``OneVsRestCalibratedSVM``,
  ``PartClassifier`` add ``fit``, scikit-learn's input validation and its estimator API).

``models.store.serialize.load(path, runtime=True)`` rebuilds a model file into these classes
(``serialize.RUNTIME`` maps each stored class to its predict-only one); the default load builds the
scikit-learn objects, which training and ``check_estimator`` need. The checks a loaded model must pass
(``_check_loaded``) are the same either way: each class names the component types it expects in
``_types``.
"""

from __future__ import annotations

import numpy as np

from models.body.parts import N_PARTS, PARTS
from models.descriptors.shape_context import DescriptorConfig

__all__ = ["CalibratedSVMModel", "ForestModel", "LinearModel", "OrientationModel", "PCAProjection", "PartModel",
           "RVRModel", "Scaler", "TreeModel", "angles_to_sincos", "frame_probabilities", "linear_kernel",
           "part_centres", "rbf_kernel", "sincos_to_angles", "wrap_angle"]


# ---------------------------------------------------------------------------------------------- kernels
def rbf_kernel(X: np.ndarray, Y: np.ndarray, gamma: float) -> np.ndarray:
    """(n_X, n_Y) ``exp(-gamma |x - y|^2)`` of float64 rows, as ``sklearn.metrics.pairwise.rbf_kernel`` computes
    it (squared distances as ``|x|^2 - 2 x.y + |y|^2`` clipped at 0, the diagonal 0 when ``Y is X``)."""
    XX = np.einsum("ij,ij->i", X, X)[:, None]
    YY = XX.T if Y is X else np.einsum("ij,ij->i", Y, Y)[None, :]
    K = -2 * (X @ Y.T)
    K += XX
    K += YY
    np.maximum(K, 0, out=K)
    if Y is X:
        np.fill_diagonal(K, 0)
    K *= -gamma
    np.exp(K, out=K)
    return K


def linear_kernel(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """(n_X, n_Y) dot products of float64 rows."""
    return X @ Y.T


def _float_rows(X, width: int | None = None, dtype=np.float64) -> np.ndarray:
    X = np.asarray(X, dtype=dtype)
    if X.ndim != 2 or (width is not None and X.shape[1] != width):
        raise ValueError(f"X: expected (n, {width if width is not None else 'd'}) rows, got shape {X.shape}")
    return X


# ------------------------------------------------------------------------------- scikit-learn's models
class Scaler:
    """``StandardScaler.transform`` on dense rows: centre and scale in the input's float dtype (float32 stays
    float32; the fitted mean and scale are cast to it first, as scikit-learn does)."""

    def transform(self, X) -> np.ndarray:
        X = np.asarray(X)
        X = np.array(X, dtype=X.dtype if X.dtype in (np.float32, np.float64) else np.float64)
        if X.ndim != 2 or X.shape[1] != self.n_features_in_:
            raise ValueError(f"X: expected (n, {self.n_features_in_}) rows, got shape {X.shape}")
        if self.with_mean:
            X -= self.mean_.astype(X.dtype)
        if self.with_std:
            X /= self.scale_.astype(X.dtype)
        return X

    def _check_loaded(self) -> None:
        from models.store.checks import check_scaler

        check_scaler(self)


class PCAProjection:
    """``PCA.inverse_transform``: coefficients back to the fitted space."""

    def inverse_transform(self, X) -> np.ndarray:
        X = np.asarray(X)
        X = _float_rows(X, self.n_components_, X.dtype if X.dtype in (np.float32, np.float64) else np.float64)
        if self.whiten:
            return X @ (np.sqrt(self.explained_variance_[:, np.newaxis]) * self.components_) + self.mean_
        return X @ self.components_ + self.mean_

    def _check_loaded(self) -> None:
        from models.store.checks import check_pca

        check_pca(self)


class LinearModel:
    """``Ridge.predict``: ``X @ coef_.T + intercept_``."""

    def predict(self, X) -> np.ndarray:
        X = _float_rows(X, self.n_features_in_)
        if self.coef_.ndim == 1:
            return X @ self.coef_ + self.intercept_
        return X @ self.coef_.T + self.intercept_

    def _check_loaded(self) -> None:
        from models.store.checks import check_ridge

        check_ridge(self)


class TreeModel:
    """A ``DecisionTreeClassifier``'s fitted attributes; its ``tree_`` is what the model file held (the compact
    arrays of a ``serialize.LazyTree`` or the node table of a ``serialize.TreeTable``)."""

    def _check_loaded(self) -> None:
        from models.store.checks import check_decision_tree
        from models.store.serialize import LazyTree, TreeTable

        check_decision_tree(self, (LazyTree, TreeTable))


class ForestModel:
    """A ``RandomForestClassifier``'s fitted attributes. ``models.estimators.forest.FlatForest`` lays out and
    walks its trees; ``predict_proba`` here is scikit-learn's walk in numpy (for leaves that are not counts)."""

    def predict_proba(self, X) -> np.ndarray:
        """(n, n_classes) the mean of the trees' leaf class fractions, trees added in order (``n_jobs=1``)."""
        X = _float_rows(X, self.n_features_in_, np.float32)
        out = np.zeros((X.shape[0], int(self.n_classes_)), dtype=np.float64)
        rows = np.arange(X.shape[0])
        for est in self.estimators_:
            t = est.tree_
            left, right, feature = t.children_left, t.children_right, t.feature
            threshold, nan_left = t.threshold, t.missing_go_to_left
            node = np.zeros(X.shape[0], dtype=np.intp)
            walking = left[node] != -1
            while walking.any():
                at = node[walking]
                x = X[rows[walking], feature[at]]
                go_left = np.where(np.isnan(x), nan_left[at] != 0, x.astype(np.float64) <= threshold[at])
                node[walking] = np.where(go_left, left[at], right[at])
                walking = left[node] != -1
            out += t.value[node, 0, :int(est.n_classes_)]
        out /= len(self.estimators_)
        return out

    def _check_loaded(self) -> None:
        from models.store.checks import check_forest

        check_forest(self, TreeModel)


# ----------------------------------------------------------------------------------------------- RVR
class RVRModel:
    """The RVM's posterior mean (and predictive std) from its relevance vectors (``models.estimators.rvm.RVR``)."""

    def _kernel(self, X, Y):
        """(n_X, n_Y) float64 kernel matrix."""
        if self.kernel == "linear":
            return linear_kernel(X, Y)
        return rbf_kernel(X, Y, self.gamma_)

    def _design(self, X):
        Phi = self._kernel(X, self.relevance_vectors_)
        if self._bias_active:
            Phi = np.hstack([Phi, np.ones((X.shape[0], 1))])
        return Phi  # (n, m_active)

    def predict(self, X, return_std=False):
        """Posterior mean (n,) or (n, k); with ``return_std`` also the predictive std, same shape.

        The std includes the noise: ``sqrt(1/beta + phi(x)^T Sigma phi(x))`` in target units.
        """
        X = _float_rows(X, self.n_features_in_)
        Phi = self._design(X)
        mean = self.y_mean_ + (Phi @ self._w) * self.y_std_
        if self._single_output:
            mean = mean[:, 0]
        if not return_std:
            return mean
        var = 1.0 / self.beta_ + np.einsum("ij,jk,ik->i", Phi, self.sigma_, Phi)
        std = np.sqrt(np.maximum(var, 0.0))[:, None] * self.y_std_
        return mean, (std[:, 0] if self._single_output else std)

    def _check_loaded(self) -> None:
        """Raise ValueError (message starting with the attribute) unless the rebuilt arrays have the shapes
        and values ``predict`` computes with (run by ``models.store.serialize`` on load)."""
        from models.store.checks import brief, expect_array, expect_float, expect_int, expect_type

        if self.kernel not in ("rbf", "linear"):
            raise ValueError(f"kernel: {brief(self.kernel)}, expected 'rbf' or 'linear'")
        if self.kernel == "rbf":
            expect_float(self.gamma_, "gamma_", positive=True)
        d = expect_int(self.n_features_in_, "n_features_in_", 1)
        rv = expect_array(self.relevance_vectors_, "relevance_vectors_", (None, d))
        bias = expect_type(self._bias_active, "_bias_active", bool)
        single = expect_type(self._single_output, "_single_output", bool)
        w = expect_array(self._w, "_w", (len(rv) + bias, None))
        k = w.shape[1]
        if single and k != 1:
            raise ValueError(f"_w: {k} outputs for a single-output model")
        expect_array(self.y_mean_, "y_mean_", (k,))
        if (expect_array(self.y_std_, "y_std_", (k,)) <= 0).any():
            raise ValueError("y_std_: expected values > 0")
        expect_array(self.sigma_, "sigma_", (len(w), len(w)))
        expect_float(self.beta_, "beta_", positive=True)


# ------------------------------------------------------------------------------------------ orientation
def angles_to_sincos(angles) -> np.ndarray:
    """(N, k) radians -> (N, 2k): ``[sin a_0 .. sin a_k-1, cos a_0 .. cos a_k-1]``."""
    a = np.asarray(angles, dtype=np.float64)
    return np.concatenate([np.sin(a), np.cos(a)], axis=1)


def sincos_to_angles(sc) -> np.ndarray:
    """(N, 2k) -> (N, k) radians in (-pi, pi]; the pair need not be unit length."""
    sc = np.asarray(sc, dtype=np.float64)
    k = sc.shape[1] // 2
    return np.arctan2(sc[:, :k], sc[:, k:])


def wrap_angle(a) -> np.ndarray:
    """Angles (radians) wrapped to [-pi, pi): the signed shortest difference when ``a = pred - true``."""
    return np.mod(np.asarray(a) + np.pi, 2 * np.pi) - np.pi


class OrientationModel:
    """Root angles from the cylindrical descriptor: scaler -> regressor -> inverse PCA -> ``atan2``, averaged
    over the descriptor's rolls (``models.estimators.orientation`` says why)."""

    def _types(self) -> dict:
        """The classes of the components a loaded model holds (scikit-learn's in ``OrientationRegressor``)."""
        return {"scaler": Scaler, "pca": PCAProjection, "rvm": RVRModel, "linear": LinearModel,
                "orientation": OrientationModel}

    def _rolls(self, X):
        """(N, D) -> (A, N, D): the descriptors turned by 0 .. A-1 angular bins."""
        a = int(self.angular_bins)
        if a < 1 or X.shape[1] % a:
            raise ValueError(f"angular_bins={self.angular_bins!r}: expected a positive divisor of the descriptor "
                             f"length {X.shape[1]}")
        grid = X.reshape(len(X), -1, a)
        return np.stack([np.roll(grid, k, axis=2).reshape(len(X), -1) for k in range(a)])

    def _heading_bins(self, heading) -> np.ndarray:
        """(N,) int: the rolls (in bins) that turn a heading to within half a bin of zero."""
        return -np.round(np.asarray(heading) / (2 * np.pi / int(self.angular_bins))).astype(np.int64)

    def _roll_rows(self, X, k) -> np.ndarray:
        """(N, D) descriptors, row i rolled by ``k[i]`` angular bins (``np.roll`` along the angular axis)."""
        a = int(self.angular_bins)
        grid = X.reshape(len(X), -1, a)
        src = (np.arange(a)[None, :] - np.asarray(k)[:, None]) % a
        return np.take_along_axis(grid, src[:, None, :], axis=2).reshape(len(X), -1)

    def predict(self, X) -> np.ndarray:
        """(N, 400) -> (N, k) angles in radians, each in (-pi, pi]."""
        X = np.asarray(X, dtype=np.float64)
        if X.ndim == 1:
            X = X[None]
        if not self.angular_bins:
            return self._predict(X)
        if getattr(self, "stage1_", None) is not None:
            step = 2 * np.pi / int(self.angular_bins)
            base = self._heading_bins(self.stage1_.predict(X)[:, -1])
            est = []
            for d in self.canonical_offsets_:
                e = self._predict(self._roll_rows(X, base + int(d)))
                e[:, -1] -= (base + int(d)) * step
                est.append(e)
            est = np.stack(est)
            return np.arctan2(np.sin(est).mean(axis=0), np.cos(est).mean(axis=0))
        turns = np.arange(int(self.angular_bins)) * 2 * np.pi / int(self.angular_bins)
        rolls = self._rolls(X)
        est = self._predict(rolls.reshape(-1, X.shape[1])).reshape(len(turns), len(X), -1)
        est[..., -1] -= turns[:, None]
        return np.arctan2(np.sin(est).mean(axis=0), np.cos(est).mean(axis=0))

    def _predict(self, X) -> np.ndarray:
        coeffs = self.regressor_.predict(self.scaler_.transform(X))
        coeffs = coeffs.reshape(len(X), -1)
        return sincos_to_angles(self.pca_.inverse_transform(coeffs))

    def _check_loaded(self) -> None:
        """Raise ValueError (message starting with the attribute) unless the rebuilt scaler, PCA and
        regressor chain fits together as ``predict`` uses it (run by ``models.store.serialize`` on load)."""
        from models.store.checks import brief, class_label, expect_array, expect_int, expect_type

        types = self._types()
        kinds = {"rvm": types["rvm"], "linear": types["linear"]}
        if not isinstance(self.kind, str) or self.kind not in kinds:
            raise ValueError(f"kind: {brief(self.kind)}, expected 'rvm' or 'linear'")
        d = expect_int(self.n_features_in_, "n_features_in_", 1)
        n_angles = expect_int(self.n_angles_, "n_angles_", 1)
        bins = expect_int(self.angular_bins, "angular_bins", 0, d)
        if bins and d % bins:
            raise ValueError(f"angular_bins: {bins} does not divide the descriptor length {d}")
        if expect_type(self.scaler_, "scaler_", types["scaler"]).n_features_in_ != d:
            raise ValueError(f"scaler_.n_features_in_: {self.scaler_.n_features_in_}, expected {d}")
        pca = expect_type(self.pca_, "pca_", types["pca"])
        if pca.n_features_in_ != 2 * n_angles:
            raise ValueError(f"pca_.n_features_in_: {pca.n_features_in_}, expected {2 * n_angles} (sin, cos per angle)")
        reg = self.regressor_
        if not isinstance(reg, kinds[self.kind]):
            raise ValueError(f"regressor_: kind {self.kind!r} holds a {class_label(kinds[self.kind])}, got a "
                             f"{class_label(type(reg))}")
        if reg.n_features_in_ != d:
            raise ValueError(f"regressor_.n_features_in_: {reg.n_features_in_}, expected {d}")
        outputs = (len(reg.y_mean_) if isinstance(reg, RVRModel) else
                   reg.coef_.shape[0] if reg.coef_.ndim == 2 else 1)
        if outputs != pca.n_components_:
            raise ValueError(f"regressor_: {outputs} outputs, the PCA has {pca.n_components_} components")
        stage1 = getattr(self, "stage1_", None)
        if stage1 is not None:
            if not bins:
                raise ValueError("stage1_: a canonical frame needs angular_bins > 0")
            expect_type(stage1, "stage1_", types["orientation"])
            if stage1.kind != "linear" or getattr(stage1, "stage1_", None) is not None:
                raise ValueError(f"stage1_: kind {brief(stage1.kind)}, expected a plain 'linear' regressor")
            if stage1.n_features_in_ != d or stage1.angular_bins != bins or stage1.n_angles_ != n_angles:
                raise ValueError(f"stage1_: takes {stage1.n_features_in_} features in {stage1.angular_bins} bins and "
                                 f"gives {stage1.n_angles_} angles, expected {d}, {bins} and {n_angles}")
            stage1._check_loaded()
            offsets = expect_array(self.canonical_offsets_, "canonical_offsets_", (None,), "iu")
            if not 1 <= len(offsets) <= bins or np.abs(offsets).max() > bins:
                raise ValueError(f"canonical_offsets_: {len(offsets)} rolls up to {np.abs(offsets).max(initial=0)}, "
                                 f"expected 1..{bins} rolls within +-{bins} bins")
        if not np.isfinite(self._output_bound()).all():
            raise ValueError("regressor_: with scaler_ and pca_, predictions on descriptors (rows >= 0 summing to 1) "
                             "would overflow")

    def _output_bound(self) -> np.ndarray:
        """Upper bounds of |sin/cos| before ``atan2`` over every descriptor the runtime can feed (rows >= 0
        summing to 1): finite means no prediction overflows into inf or NaN."""
        sc, reg, pca = self.scaler_, self.regressor_, self.pca_
        with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
            z = 1.0 + (np.abs(sc.mean_) if sc.mean_ is not None else 0.0)
            z = z / sc.scale_ if sc.scale_ is not None else z * np.ones(self.n_features_in_)
            if isinstance(reg, RVRModel):
                phi = (np.abs(reg.relevance_vectors_) @ z if reg.kernel == "linear"
                       else np.ones(len(reg.relevance_vectors_)))
                phi = np.append(phi, 1.0) if reg._bias_active else phi
                out = (phi @ np.abs(reg._w)) * reg.y_std_ + np.abs(reg.y_mean_)
            else:
                out = np.abs(np.atleast_2d(reg.coef_)) @ z + np.abs(np.asarray(reg.intercept_, dtype=np.float64))
            comp = np.abs(pca.components_)
            if pca.whiten:
                comp = comp * np.sqrt(pca.explained_variance_)[:, None]
            return np.atleast_1d(out) @ comp + np.abs(pca.mean_)


# ------------------------------------------------------------------------------------ calibrated SVMs
class CalibratedSVMModel:
    """Per-class logistic calibration of linear SVM decisions, normalised over classes
    (``models.estimators.calibrated_svm``)."""

    def _rows(self, X):
        return _float_rows(X, self.n_features_in_)

    def svm_decision(self, X):
        """(n, n_classes) raw SVM decisions ``w_c . x + b_c``; -inf for absent classes."""
        X = self._rows(X)
        F = X @ self.coef_.T + self.intercept_
        F[:, ~self.present_] = -np.inf
        return F

    def predict_log_proba(self, X):
        """(n, n_classes) log of ``predict_proba`` (-inf for absent classes)."""
        X = self._rows(X)
        out = np.full((X.shape[0], len(self.classes_)), -np.inf)
        cols = np.flatnonzero(self.present_)
        if len(cols) == 1:
            out[:, cols[0]] = 0.0
            return out
        A, B = self.calibration_[cols, 0], self.calibration_[cols, 1]
        z = (X @ self.coef_[cols].T + self.intercept_[cols]) * A + B
        logp = -np.logaddexp(0.0, z)  # log of eq. 1, per class
        logp -= logp.max(axis=1, keepdims=True)
        logp -= np.log(np.exp(logp).sum(axis=1, keepdims=True))
        out[:, cols] = logp
        return out

    def predict_proba(self, X):
        """(n, n_classes) calibrated probabilities normalised over classes; absent classes are 0."""
        return np.exp(self.predict_log_proba(X))

    def predict(self, X):
        """(n,) the label with the highest calibrated probability."""
        best = np.argmax(self.predict_log_proba(X), axis=1)
        return self.classes_[best]

    def _check_loaded(self) -> None:
        """Raise ValueError (message starting with the attribute) unless the rebuilt arrays have the shapes
        and values ``predict_log_proba`` computes with (run by ``models.store.serialize`` on load)."""
        from models.store.checks import expect_array, expect_int

        classes = expect_array(self.classes_, "classes_", (None,), "iuf")
        k = len(classes)
        if k == 0 or (np.diff(classes) <= 0).any():
            raise ValueError("classes_: expected strictly increasing labels")
        d = expect_int(self.n_features_in_, "n_features_in_", 1)
        present = expect_array(self.present_, "present_", (k,), "b")
        if not present.any():
            raise ValueError("present_: no class was seen in training")
        expect_array(self.coef_, "coef_", (k, d))
        expect_array(self.intercept_, "intercept_", (k,))
        cal = expect_array(self.calibration_, "calibration_", (k, 2), finite=False)
        ab = cal[present]
        if present.sum() > 1 and not np.isfinite(ab).all():
            raise ValueError("calibration_: non-finite (A, B) of a class seen in training")


# ------------------------------------------------------------------------------------ part classifier
class PartModel:
    """Part probabilities (n, 31) from shape contexts (``models.estimators.part_classifier``): the forest through
    ``FlatForest``, the SVMs after their scaler."""

    def _types(self) -> dict:
        """The classes of the components a loaded model holds (scikit-learn's in ``PartClassifier``)."""
        return {"rf": ForestModel, "svm": CalibratedSVMModel, "scaler": Scaler}

    def __getstate__(self):
        state = self.__dict__.copy()
        state.pop("_flat_forest", None)  # rebuilt from estimator_ on first use
        state.pop("_flat_context", None)  # and from context_
        return state

    def _check_loaded(self) -> None:
        """Raise ValueError (message starting with the attribute) unless this rebuilt classifier is one
        ``predict_proba`` and the pose runtime use as trained: see ``models.estimators.part_classifier``."""
        from models.store.checks import brief, class_label, expect_array, expect_int, expect_type

        types = self._types()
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
        from models.descriptors.voxel_features import VoxelFeatureConfig

        fcfg = getattr(self, "voxel_features_", None)       # absent in files saved before the features existed
        if fcfg is not None:
            fcfg = VoxelFeatureConfig.from_dict(dict(expect_type(fcfg, "voxel_features_", dict)))
            if self.kind != "rf":
                raise ValueError("voxel_features_: only the forest takes them")
        width = cfg.sc_dim + (0 if fcfg is None else fcfg.dim)
        if expect_int(self.n_features_in_, "n_features_in_", 1) != width:
            raise ValueError(f"n_features_in_: {self.n_features_in_}, the descriptor config gives {width}"
                             + ("" if fcfg is None else " with the voxel features"))
        if np.asarray(expect_array(self.classes_, "classes_", (N_PARTS,), "iu")).tolist() != list(range(N_PARTS)):
            raise ValueError(f"classes_: expected 0..{N_PARTS - 1}")
        if self.part_names_ != tuple(PARTS):
            raise ValueError(f"part_names_: expected the {N_PARTS} names of models.body.parts.PARTS")
        est = self.estimator_
        if not isinstance(est, types[self.kind]):
            raise ValueError(f"estimator_: kind {self.kind!r} holds a {kinds[self.kind]}, got a "
                             f"{class_label(type(est))}")
        _check_classifier(est, "estimator_", width)
        ctx = getattr(self, "context_", None)                 # absent in files saved before the context stage
        if ctx is not None:
            from models.descriptors.part_context import ContextConfig

            if self.kind != "rf":
                raise ValueError("context_: only the forest has a context stage")
            ccfg = ContextConfig.from_dict(dict(expect_type(self.context_config_, "context_config_", dict)))
            if not isinstance(ctx, types["rf"]):
                raise ValueError(f"context_: expected a RandomForestClassifier, got a {class_label(type(ctx))}")
            _check_classifier(ctx, "context_", ccfg.dim(N_PARTS, 0 if fcfg is None else fcfg.n_features))
        if self.kind == "rf":
            if self.scaler_ is not None:
                raise ValueError("scaler_: a forest is scale-invariant and takes no scaler")
        else:
            scaler = expect_type(self.scaler_, "scaler_", types["scaler"])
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

    def prepare(self) -> None:
        """Build now what the first prediction would (the forests' tables, ~0.05 s each), so that it costs what
        a later one does: ``PoseEstimator.load`` calls it."""
        self._forest()
        self._forest("context_")

    def _forest(self, attr: str = "estimator_"):
        """The FlatForest of the fitted forest ``attr`` (``estimator_``, or ``context_``), or None (SVM, no
        context stage, or leaves that are not counts: the forest's own walk)."""
        if self.kind != "rf" or getattr(self, attr, None) is None:
            return None
        key = "_flat_forest" if attr == "estimator_" else "_flat_context"
        flat = self.__dict__.get(key)
        if flat is None:
            from models.estimators.forest import FlatForest, LeafValuesNotCounts

            try:
                flat = FlatForest.from_sklearn(getattr(self, attr))
            except LeafValuesNotCounts:
                return None
            self.__dict__[key] = flat
        return flat

    @property
    def has_context(self) -> bool:
        """Whether the model has a context stage (``predict_parts`` runs it)."""
        return getattr(self, "context_", None) is not None

    def _transform(self, X):
        X = np.asarray(X, dtype=np.float32)
        if X.ndim != 2 or X.shape[1] != self.n_features_in_:
            raise ValueError(f"X: expected (n, {self.n_features_in_}) shape contexts, got {X.shape}")
        return X if self.scaler_ is None else self.scaler_.transform(X).astype(np.float32)

    def predict_proba(self, X) -> np.ndarray:
        """(n, 1600) -> (n, 31) float64 probabilities of the first stage, columns in ``PARTS`` order, rows sum
        to 1. A frame's labels are ``predict_parts``: the context stage needs the frame's other voxels."""
        return _parts_proba(self.estimator_, self._forest(), self._transform(X))

    def predict_parts(self, X, points) -> np.ndarray:
        """(n, 31) float64 probabilities of one frame's sampled voxels: the first stage's, then, if the model
        has a context stage (``context_``), the context forest's on them and their means around each voxel
        (``models.descriptors.part_context``). X: the voxels' input rows; points: (n, 3) their centres, metres."""
        return frame_probabilities(self, X, points)[0]

    def context_proba(self, first, X, points) -> np.ndarray:
        """(n, 31) the context stage's probabilities from the first stage's ``first`` (``predict_proba(X)``)."""
        p = np.asarray(first, dtype=np.float64)
        from models.descriptors.part_context import ContextConfig, context_features
        from models.descriptors.voxel_features import feature_config_of

        fcfg = feature_config_of(self)
        sc_dim = self.descriptor_config_.sc_dim
        extra = None if fcfg is None else np.asarray(X, dtype=np.float32)[:, sc_dim: sc_dim + fcfg.n_features]
        F = context_features(p, points, extra, ContextConfig.from_dict(dict(self.context_config_)))
        return _parts_proba(self.context_, self._forest("context_"), F)

    def predict(self, X) -> np.ndarray:
        """(n,) int64 part indices (argmax of ``predict_proba``)."""
        return np.argmax(self.predict_proba(X), axis=1)

    def part_centres(self, points, proba, k: int = 5) -> np.ndarray:
        """See ``part_centres``."""
        return part_centres(points, proba, k=k)


def frame_probabilities(part_model, X, points) -> tuple[np.ndarray, np.ndarray]:
    """(probabilities, the first stage's) of one frame's sampled voxels: ``part_model.predict_proba(X)``,
    then its context stage where it has one (``PartModel.context_proba``; else both are the same array).
    The first stage's say how sure the voxels' own evidence is: the context stage, which smooths labels
    over their neighbours, is surer of a body read the wrong way up too (``models.pose.turned``)."""
    first = np.asarray(part_model.predict_proba(X), dtype=np.float64)
    if not getattr(part_model, "has_context", False):
        return first, first
    return part_model.context_proba(first, X, points), first


def _check_classifier(est, name: str, width: int) -> None:
    """A part classifier component ``name`` reads inputs of ``width`` columns and predicts part indices."""
    from models.store.checks import expect_array, expect_int

    if expect_int(est.n_features_in_, f"{name}.n_features_in_", 1) != width:
        raise ValueError(f"{name}.n_features_in_: {est.n_features_in_}, the input width is {width}")
    cls = expect_array(est.classes_, f"{name}.classes_", (None,), "iu")
    if len(cls) == 0 or cls.min() < 0 or cls.max() >= N_PARTS or (np.diff(cls) <= 0).any():
        raise ValueError(f"{name}.classes_: expected increasing part indices in 0..{N_PARTS - 1}")
    for i, t in enumerate(getattr(est, "estimators_", ())):
        tree = t.tree_
        feature = tree.feature[tree.children_left != -1]
        if tree.n_features != width or (feature.size and (feature.min() < 0 or feature.max() >= width)):
            raise ValueError(f"{name}.estimators_[{i}].tree_: splits on features up to "
                             f"{feature.max(initial=0)} of {tree.n_features}, the input width is {width}")


def _parts_proba(est, forest, X) -> np.ndarray:
    """(n, 31) probabilities of classifier ``est`` (through its FlatForest ``forest`` unless None), rows sum to 1."""
    p = est.predict_proba(X) if forest is None else forest.predict_proba(X)
    cls = np.asarray(est.classes_).astype(np.int64)
    out = np.zeros((len(p), N_PARTS))
    out[:, cls] = p
    s = out.sum(axis=1, keepdims=True)
    return out / np.where(s > 0, s, 1.0)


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
