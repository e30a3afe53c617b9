"""Root orientation from the cylindrical descriptor (the paper's RVM regressor, and its linear variant).

Angles wrap, so they are not regressed directly: each angle becomes (sin, cos), the 6 numbers are
reduced to 3 by PCA (fitted on the training targets, as in the paper), a regressor maps the
standardised 400-d descriptor to those 3 coefficients, and a prediction goes back through the inverse
PCA and ``atan2`` per sin/cos pair. Everything inference needs (scaler, PCA, regressor) is fitted inside
this one estimator, so an artifact of it is self-contained.

Turning is a roll: the cylindrical descriptor's angular bins are the last axis of its
(axial, radial, angular) layout, so a person turned by k bin widths about the vertical axis gives the
same descriptor with that axis rolled by k (exactly, since the bins are measured from the hull's own
centroid). With ``angular_bins`` set, ``fit`` therefore adds every training frame at all its rolls (yaw
moved by the same k bin widths) and ``predict`` averages the estimates from all rolls of the input (each
turned back, a circular mean): the model becomes equivariant to turning by construction instead of
having to learn each heading from the few frames that face it. Measured on the default dataset's
held-out splits (RVM, yaw): test 20.4 -> 16.6 deg, val 18.2 -> 13.2 deg (see the README).

The RVM with ``angular_bins`` works in a canonical frame instead. Fitted on every roll of every frame, it
has to learn the whole circle of headings from rows that are exact turns of each other, and it keeps
most of them as relevance vectors. So a roll-equivariant ridge regressor (``stage1_``) first gives a
heading; the descriptor is rolled by the whole bins that bring that heading to zero, and the RVM only
learns the angles left in that frame, from each frame at the rolls ``CANONICAL_OFFSETS`` around it. The
heading it is fitted on is the ridge's out-of-fold estimate (``STAGE1_FOLDS`` folds), so the rows carry
the errors the ridge makes on frames it has not seen. A prediction averages the RVM over the same rolls
around the ridge's heading (a circular mean, each turned back), so the model stays exactly equivariant
to turns by whole bins. Models fitted without ``stage1_`` predict by the average over all rolls.
"""

from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin, clone
from sklearn.decomposition import PCA
from sklearn.linear_model import Ridge
from sklearn.preprocessing import StandardScaler
from sklearn.utils.validation import check_is_fitted

__all__ = ["OrientationRegressor", "angles_to_sincos", "sincos_to_angles", "wrap_angle", "CANONICAL_OFFSETS",
           "STAGE1_FOLDS"]

#: Rolls (in angular bins) around the ridge's heading that the canonical RVM is fitted on and averages over.
CANONICAL_OFFSETS = (-1, 0, 1)
#: Folds of the ridge's out-of-fold headings the canonical RVM is fitted on.
STAGE1_FOLDS = 5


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


class OrientationRegressor(RegressorMixin, BaseEstimator):
    """Descriptor (N, 400) -> root angles (N, 3), radians (extrinsic xyz Euler, world frame).

    Parameters
    ----------
    kind : {"rvm", "linear"}
        "rvm": ``models.estimators.rvm.RVR`` with an RBF kernel (the paper's non-linear model); "linear": ridge
        regression (the paper's linear model).
    n_components : int
        PCA dimensions kept from the 6 sin/cos targets (3 in the paper).
    alpha : float
        Ridge penalty (``kind="linear"``).
    rvm_params : dict or None
        Extra ``RVR`` parameters (e.g. ``{"gamma": 0.001, "noise": 0.5}``; ``max_iter`` is 5000 unless given).
    angular_bins : int
        0: no roll equivariance. Else the number of angular bins, the descriptor's last (fastest) axis;
        the last angle in ``y`` is the turn about world Z (yaw). See the module docstring.
    max_samples : int or None
        Cap on training rows after the rolls (a reproducible subset; the RVM's cost grows with N^2).
    random_state : int
        Seed of that subset.

    Attributes
    ----------
    scaler_ : StandardScaler on the descriptor. pca_ : PCA on the sin/cos targets.
    regressor_ : the fitted RVR or Ridge. n_relevance_vectors_ : int or None (RVM only).
    n_train_rows_ : rows the regressor was fitted on (after rolls and ``max_samples``).
    stage1_ : the ridge ``OrientationRegressor`` giving the canonical frame (RVM with ``angular_bins`` only).
    canonical_offsets_ : (r,) int, the rolls around its heading (``CANONICAL_OFFSETS``).
    """

    def __init__(self, kind="rvm", n_components=3, alpha=1.0, rvm_params=None, angular_bins=0, max_samples=None,
                 random_state=0):
        self.kind = kind
        self.n_components = n_components
        self.alpha = alpha
        self.rvm_params = rvm_params
        self.angular_bins = angular_bins
        self.max_samples = max_samples
        self.random_state = random_state

    def _rolls(self, X):
        """(N, D) -> (A, N, D): the descriptors turned by 0 .. A-1 angular bins."""
        a = int(self.angular_bins)
        if a < 1 or X.shape[1] % a:
            raise ValueError(f"angular_bins={self.angular_bins!r}: expected a positive divisor of the descriptor "
                             f"length {X.shape[1]}")
        grid = X.reshape(len(X), -1, a)
        return np.stack([np.roll(grid, k, axis=2).reshape(len(X), -1) for k in range(a)])

    def _make_regressor(self):
        if self.kind == "linear":
            return Ridge(alpha=self.alpha)
        if self.kind == "rvm":
            from models.estimators.rvm import RVR

            params = {"kernel": "rbf", "max_iter": 5000}
            params.update(self.rvm_params or {})
            return RVR(**params)
        raise ValueError(f"kind={self.kind!r}: expected 'rvm' or 'linear'")

    def _canonical(self) -> bool:
        return self.kind == "rvm" and bool(self.angular_bins)

    def fit(self, X, y, groups=None):
        """X: (N, 400) descriptors; y: (N, k) root angles in radians; groups: (N,) labels (e.g. sequences)
        that the canonical RVM's out-of-fold headings keep within one fold (default: contiguous folds).
        Returns self."""
        X = np.asarray(X, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if y.ndim != 2 or len(y) != len(X):
            raise ValueError(f"y: expected (N, k) angles with N={len(X)}, got shape {y.shape}")
        reg = self._make_regressor()
        self.n_angles_ = y.shape[1]
        self.n_features_in_ = X.shape[1]
        for attr in ("stage1_", "canonical_offsets_"):
            self.__dict__.pop(attr, None)
        if self._canonical():
            X, y = self._canonical_rows(X, y, groups)
        elif self.angular_bins:
            step = 2 * np.pi / int(self.angular_bins)
            turns = np.arange(int(self.angular_bins)) * step
            X = self._rolls(X).reshape(-1, X.shape[1])
            y = np.repeat(y[None], len(turns), axis=0)
            y[..., -1] = wrap_angle(y[..., -1] + turns[:, None])
            y = y.reshape(-1, y.shape[-1])
        if self.max_samples is not None and len(X) > int(self.max_samples):
            keep = np.sort(np.random.default_rng(self.random_state).choice(len(X), int(self.max_samples),
                                                                             replace=False))
            X, y = X[keep], y[keep]
        self.scaler_ = StandardScaler().fit(X)
        targets = angles_to_sincos(y)
        self.pca_ = PCA(n_components=min(self.n_components, targets.shape[1])).fit(targets)
        self.regressor_ = clone(reg).fit(self.scaler_.transform(X), self.pca_.transform(targets))
        self.n_relevance_vectors_ = getattr(self.regressor_, "n_relevance_vectors_", None)
        self.n_train_rows_ = int(len(X))
        return self

    def _stage1(self):
        return OrientationRegressor(kind="linear", n_components=self.n_components, alpha=self.alpha,
                                    angular_bins=self.angular_bins)

    def _canonical_rows(self, X, y, groups):
        """The rows the canonical RVM is fitted on: each frame rolled to the whole bins around its
        out-of-fold ridge heading, the yaw turned with it. Also fits ``stage1_`` on every frame."""
        from sklearn.model_selection import GroupKFold, KFold

        self.stage1_ = self._stage1().fit(X, y)
        self.canonical_offsets_ = np.asarray(CANONICAL_OFFSETS, dtype=np.int64)
        folds = min(STAGE1_FOLDS, len(X))
        if groups is not None and len(np.unique(groups)) >= folds >= 2:
            splits = GroupKFold(folds).split(X, groups=np.asarray(groups))
        else:
            splits = KFold(folds).split(X) if folds >= 2 else [(np.arange(len(X)), np.arange(len(X)))]
        heading = np.empty(len(X))
        for fit_rows, held_rows in splits:
            heading[held_rows] = self._stage1().fit(X[fit_rows], y[fit_rows]).predict(X[held_rows])[:, -1]
        base = self._heading_bins(heading)
        rows, targets = [], []
        for d in self.canonical_offsets_:
            k = base + int(d)
            rows.append(self._roll_rows(X, k))
            t = y.copy()
            t[:, -1] = wrap_angle(t[:, -1] + k * (2 * np.pi / int(self.angular_bins)))
            targets.append(t)
        return np.concatenate(rows), np.concatenate(targets)

    def _heading_bins(self, heading) -> np.ndarray:
        """(N,) int: the rolls (in bins) that turn a heading to within half a bin of zero."""
        return -np.round(np.asarray(heading) / (2 * np.pi / int(self.angular_bins))).astype(np.int64)

    def _roll_rows(self, X, k) -> np.ndarray:
        """(N, D) descriptors, row i rolled by ``k[i]`` angular bins (``np.roll`` along the angular axis)."""
        a = int(self.angular_bins)
        grid = X.reshape(len(X), -1, a)
        src = (np.arange(a)[None, :] - np.asarray(k)[:, None]) % a
        return np.take_along_axis(grid, src[:, None, :], axis=2).reshape(len(X), -1)

    def _check_loaded(self) -> None:
        """Raise ValueError (message starting with the attribute) unless the rebuilt scaler, PCA and
        regressor chain fits together as ``predict`` uses it (run by ``models.store.serialize`` on load)."""
        from models.estimators.rvm import RVR
        from models.store.checks import brief, expect_array, expect_int, expect_type

        kinds = {"rvm": RVR, "linear": Ridge}
        if not isinstance(self.kind, str) or self.kind not in kinds:
            raise ValueError(f"kind: {brief(self.kind)}, expected 'rvm' or 'linear'")
        d = expect_int(self.n_features_in_, "n_features_in_", 1)
        n_angles = expect_int(self.n_angles_, "n_angles_", 1)
        bins = expect_int(self.angular_bins, "angular_bins", 0, d)
        if bins and d % bins:
            raise ValueError(f"angular_bins: {bins} does not divide the descriptor length {d}")
        if expect_type(self.scaler_, "scaler_", StandardScaler).n_features_in_ != d:
            raise ValueError(f"scaler_.n_features_in_: {self.scaler_.n_features_in_}, expected {d}")
        pca = expect_type(self.pca_, "pca_", PCA)
        if pca.n_features_in_ != 2 * n_angles:
            raise ValueError(f"pca_.n_features_in_: {pca.n_features_in_}, expected {2 * n_angles} (sin, cos per angle)")
        reg = self.regressor_
        if not isinstance(reg, kinds[self.kind]):
            raise ValueError(f"regressor_: kind {self.kind!r} holds a {kinds[self.kind].__name__}, got a "
                             f"{type(reg).__name__}")
        if reg.n_features_in_ != d:
            raise ValueError(f"regressor_.n_features_in_: {reg.n_features_in_}, expected {d}")
        outputs = (len(reg.y_mean_) if isinstance(reg, RVR) else
                   reg.coef_.shape[0] if reg.coef_.ndim == 2 else 1)
        if outputs != pca.n_components_:
            raise ValueError(f"regressor_: {outputs} outputs, the PCA has {pca.n_components_} components")
        stage1 = getattr(self, "stage1_", None)
        if stage1 is not None:
            if not bins:
                raise ValueError("stage1_: a canonical frame needs angular_bins > 0")
            expect_type(stage1, "stage1_", OrientationRegressor)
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
        from models.estimators.rvm import RVR

        sc, reg, pca = self.scaler_, self.regressor_, self.pca_
        with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
            z = 1.0 + (np.abs(sc.mean_) if sc.mean_ is not None else 0.0)
            z = z / sc.scale_ if sc.scale_ is not None else z * np.ones(self.n_features_in_)
            if isinstance(reg, RVR):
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

    def predict(self, X) -> np.ndarray:
        """(N, 400) -> (N, k) angles in radians, each in (-pi, pi]."""
        check_is_fitted(self, "regressor_")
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

    def score(self, X, y, sample_weight=None):
        """Negative mean absolute wrapped angle error in radians (higher is better, as sklearn expects)."""
        err = np.abs(wrap_angle(self.predict(X) - np.asarray(y)))
        return -float(np.average(err.mean(axis=1), weights=sample_weight))
