"""Root orientation from the cylindrical descriptor (the paper's RVM regressor, and its linear variant).

Angles wrap, so they are not regressed directly: each angle becomes (sin, cos), the 6 numbers are
reduced to 3 by PCA (fitted on the training targets, as in the paper), a regressor maps the
standardised 400-d descriptor to those 3 coefficients, and a prediction goes back through the inverse
PCA and ``atan2`` per sin/cos pair. Everything inference needs (scaler, PCA, regressor) is fitted inside
this one estimator, so an artifact of it is self-contained. The prediction is
``models.estimators.predictors.OrientationModel`` (no scikit-learn: what the pose runtime loads), which
``OrientationRegressor`` subclasses with the fitting.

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

from models.estimators.predictors import OrientationModel, angles_to_sincos, sincos_to_angles, wrap_angle

__all__ = ["OrientationRegressor", "angles_to_sincos", "sincos_to_angles", "wrap_angle", "CANONICAL_OFFSETS",
           "STAGE1_FOLDS"]

#: Rolls (in angular bins) around the ridge's heading that the canonical RVM is fitted on and averages over.
CANONICAL_OFFSETS = (-1, 0, 1)
#: Folds of the ridge's out-of-fold headings the canonical RVM is fitted on.
STAGE1_FOLDS = 5


class OrientationRegressor(RegressorMixin, BaseEstimator, OrientationModel):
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

    def _types(self) -> dict:
        from models.estimators.rvm import RVR

        return {"scaler": StandardScaler, "pca": PCA, "rvm": RVR, "linear": Ridge, "orientation": OrientationRegressor}

    def predict(self, X) -> np.ndarray:
        """(N, 400) -> (N, k) angles in radians, each in (-pi, pi] (``OrientationModel.predict``)."""
        check_is_fitted(self, "regressor_")
        return super().predict(X)

    def score(self, X, y, sample_weight=None):
        """Negative mean absolute wrapped angle error in radians (higher is better, as sklearn expects)."""
        err = np.abs(wrap_angle(self.predict(X) - np.asarray(y)))
        return -float(np.average(err.mean(axis=1), weights=sample_weight))
