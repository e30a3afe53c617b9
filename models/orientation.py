"""Root orientation from the cylindrical descriptor (the paper's RVM regressor, and its linear variant).

Angles wrap, so they are not regressed directly: each angle becomes (sin, cos), the 6 numbers are
reduced to 3 by PCA (fitted on the training targets, as in the paper), a regressor maps the
standardised 400-d descriptor to those 3 coefficients, and a prediction goes back through the inverse
PCA and ``atan2`` per sin/cos pair. Everything inference needs (scaler, PCA, regressor) is fitted inside
this one estimator, so an artifact of it is self-contained.
"""

from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin, clone
from sklearn.decomposition import PCA
from sklearn.linear_model import Ridge
from sklearn.preprocessing import StandardScaler
from sklearn.utils.validation import check_is_fitted

__all__ = ["OrientationRegressor", "angles_to_sincos", "sincos_to_angles", "wrap_angle"]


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
        "rvm": ``models.rvm.RVR`` with an RBF kernel (the paper's non-linear model); "linear": ridge
        regression (the paper's linear model).
    n_components : int
        PCA dimensions kept from the 6 sin/cos targets (3 in the paper).
    alpha : float
        Ridge penalty (``kind="linear"``).
    rvm_params : dict or None
        Extra ``RVR`` parameters (e.g. ``{"gamma": 0.002, "max_iter": 1000}``).

    Attributes
    ----------
    scaler_ : StandardScaler on the descriptor. pca_ : PCA on the sin/cos targets.
    regressor_ : the fitted RVR or Ridge. n_relevance_vectors_ : int or None (RVM only).
    """

    def __init__(self, kind="rvm", n_components=3, alpha=1.0, rvm_params=None):
        self.kind = kind
        self.n_components = n_components
        self.alpha = alpha
        self.rvm_params = rvm_params

    def _make_regressor(self):
        if self.kind == "linear":
            return Ridge(alpha=self.alpha)
        if self.kind == "rvm":
            from models.rvm import RVR

            params = {"kernel": "rbf", "max_iter": 1000}
            params.update(self.rvm_params or {})
            return RVR(**params)
        raise ValueError(f"kind={self.kind!r}: expected 'rvm' or 'linear'")

    def fit(self, X, y):
        """X: (N, 400) descriptors; y: (N, k) root angles in radians. Returns self."""
        X = np.asarray(X, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if y.ndim != 2 or len(y) != len(X):
            raise ValueError(f"y: expected (N, k) angles with N={len(X)}, got shape {y.shape}")
        reg = self._make_regressor()
        self.n_angles_ = y.shape[1]
        self.n_features_in_ = X.shape[1]
        self.scaler_ = StandardScaler().fit(X)
        targets = angles_to_sincos(y)
        self.pca_ = PCA(n_components=min(self.n_components, targets.shape[1])).fit(targets)
        self.regressor_ = clone(reg).fit(self.scaler_.transform(X), self.pca_.transform(targets))
        self.n_relevance_vectors_ = getattr(self.regressor_, "n_relevance_vectors_", None)
        return self

    def predict(self, X) -> np.ndarray:
        """(N, 400) -> (N, k) angles in radians, each in (-pi, pi]."""
        check_is_fitted(self, "regressor_")
        X = np.asarray(X, dtype=np.float64)
        if X.ndim == 1:
            X = X[None]
        coeffs = self.regressor_.predict(self.scaler_.transform(X))
        coeffs = coeffs.reshape(len(X), -1)
        return sincos_to_angles(self.pca_.inverse_transform(coeffs))

    def score(self, X, y, sample_weight=None):
        """Negative mean absolute wrapped angle error in radians (higher is better, as sklearn expects)."""
        err = np.abs(wrap_angle(self.predict(X) - np.asarray(y)))
        return -float(np.average(err.mean(axis=1), weights=sample_weight))
