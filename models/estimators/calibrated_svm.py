"""One-vs-rest linear SVMs with per-class logistic calibration (the paper's eq. 1).

Each part c gets a linear SVM ``f_c(x) = w_c . x + b_c`` (liblinear, squared hinge, one-vs-rest),
and a 1-D logistic map ``p_c = 1 / (1 + exp(A_c f_c + B_c))`` fitted by IRLS (Newton) on
Platt-smoothed targets. The calibrated scores are then normalised over classes so that
``predict_proba`` rows sum to 1 (the per-class sigmoids are independent and need not).

Calibration data: by default the SVMs' decisions on their own training set (``calibration_cv=None``).
Why: with n >> n_features (20000 voxels x 1600-d shape contexts) a linear SVM barely overfits, so
training decisions are close to held-out ones, and Platt's target smoothing already tempers the
overconfidence; cross-fitting costs ``calibration_cv + 1`` SVM fits (~80 s each at full size).
``calibration_cv=k`` fits the sigmoids on k-fold out-of-fold decisions instead (Platt's advice).

Sparse input (CSR) is accepted and is what ``models.estimators.part_classifier`` passes: liblinear's work per
pass is proportional to the non-zeros, and shape contexts are mostly zero, so scaling without centring
keeps the problem several times cheaper per pass (and, measured, it needs fewer passes).

Absent classes: with ``classes=`` (e.g. all 31 part labels) a class with no training sample gets no
SVM; its ``predict_proba`` column is exactly 0 and it is never predicted.

The prediction is ``models.estimators.predictors.CalibratedSVMModel`` (no scikit-learn: what the pose runtime
loads); ``OneVsRestCalibratedSVM`` subclasses it with the fitting and scikit-learn's input checks.
"""

from __future__ import annotations

import numbers
import warnings

import numpy as np
from sklearn.base import BaseEstimator, ClassifierMixin
from sklearn.exceptions import ConvergenceWarning
from sklearn.model_selection import StratifiedKFold
from sklearn.svm import LinearSVC
from sklearn.utils.multiclass import check_classification_targets
from sklearn.utils.validation import check_is_fitted

from models.estimators.predictors import CalibratedSVMModel

try:  # scikit-learn >= 1.6
    from sklearn.utils.validation import validate_data as _validate_data
except ImportError:  # pragma: no cover - older scikit-learn
    def _validate_data(est, *args, **kwargs):
        return est._validate_data(*args, **kwargs)

__all__ = ["OneVsRestCalibratedSVM", "fit_logistic_irls", "platt_targets"]


def platt_targets(y: np.ndarray) -> np.ndarray:
    """(n,) soft targets: ``(N+ + 1)/(N+ + 2)`` for positives, ``1/(N- + 2)`` for negatives (Platt 1999).

    Keeps the sigmoid finite on separable decisions and shrinks it towards the class prior.
    """
    y = np.asarray(y, dtype=bool)
    n_pos = int(y.sum())
    n_neg = y.size - n_pos
    return np.where(y, (n_pos + 1.0) / (n_pos + 2.0), 1.0 / (n_neg + 2.0))


def fit_logistic_irls(
    f: np.ndarray, y: np.ndarray, *, smooth: bool = True, max_iter: int = 100, tol: float = 1e-10
) -> tuple[float, float]:
    """Fit ``p(y=1 | f) = 1 / (1 + exp(A f + B))`` by IRLS; return ``(A, B)``.

    f: (n,) decision values; y: (n,) bool / {0, 1} labels. smooth: use Platt's targets instead of
    the hard labels (without it, separable data has no finite optimum). Newton's method on the
    cross-entropy is IRLS: each step solves the 2x2 weighted least-squares system with weights
    ``p (1 - p)``; a step is halved until the loss does not increase.
    """
    f = np.asarray(f, dtype=np.float64).ravel()
    y = np.asarray(y).ravel().astype(bool)
    if f.shape != y.shape:
        raise ValueError(f"f and y: expected the same length, got {f.shape[0]} and {y.shape[0]}")
    if f.size == 0:
        raise ValueError("fit_logistic_irls: no samples")
    t = platt_targets(y) if smooth else y.astype(np.float64)
    n_pos = float(y.sum())
    A, B = 0.0, float(np.log((y.size - n_pos + 1.0) / (n_pos + 1.0)))

    def loss(A, B):
        z = A * f + B
        # -[t log p + (1 - t) log(1 - p)] with p = sigmoid(-z), written stably.
        return float(np.sum(t * np.logaddexp(0.0, z) + (1.0 - t) * np.logaddexp(0.0, -z)))

    current = loss(A, B)
    for _ in range(max_iter):
        z = A * f + B
        p = 0.5 * (1.0 + np.tanh(-0.5 * z))  # sigmoid(-z) without overflow
        r = t - p  # dLoss/dz
        g = np.array([r @ f, r.sum()])
        w = p * (1.0 - p)
        H = np.array([[w @ (f * f), w @ f], [w @ f, w.sum()]])
        H[np.diag_indices(2)] += 1e-12 * (1.0 + np.abs(np.diag(H)))
        try:
            step = np.linalg.solve(H, g)
        except np.linalg.LinAlgError:
            step = g / max(np.abs(np.diag(H)).max(), 1e-12)
        scale = 1.0
        while True:
            A_new, B_new = A - scale * step[0], B - scale * step[1]
            new = loss(A_new, B_new)
            if new <= current + 1e-12 * abs(current) or scale < 1e-10:
                break
            scale *= 0.5
        done = abs(A_new - A) <= tol * (1.0 + abs(A)) and abs(B_new - B) <= tol * (1.0 + abs(B))
        A, B, current = A_new, B_new, new
        if done:
            break
    return float(A), float(B)


def _fit_binary(svm, X, positive):
    """One class against the rest: (1, d) weights, (1,) bias, passes (a joblib job; its convergence
    warning is left to the caller, which issues one for all classes)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        svm.fit(X, positive)
    return svm.coef_, svm.intercept_, int(np.max(svm.n_iter_))


class OneVsRestCalibratedSVM(ClassifierMixin, BaseEstimator, CalibratedSVMModel):
    """One-vs-rest linear SVMs, each calibrated to a probability by a logistic fit (IRLS).

    Parameters
    ----------
    C : float — SVM regularisation (larger = less).
    classes : sequence or None — all labels that may occur (e.g. the 31 parts); labels absent from
        the training set get probability 0. None: the labels seen in ``fit``.
    calibration_cv : None or int >= 2 — None: calibrate on the training decisions; k: on k-fold
        out-of-fold decisions (module docstring says why the default).
    smooth_targets : bool — Platt's target smoothing in the calibration.
    dual, tol, max_iter, random_state — passed to ``sklearn.svm.LinearSVC``
        (``dual="auto"`` solves the primal when n_samples > n_features, much faster here).
        No ``class_weight``: the calibration refits each class's prior, which would undo it.
    per_class : bool — fit the one-vs-rest problems as separate binary SVMs (a progress bar per class,
        ``n_jobs`` processes); False: one liblinear multi-class call (the same problems, but its
        random pass order runs on across classes, so the hyperplanes differ within ``tol``).
    n_jobs : int or None — processes for ``per_class`` (joblib; None = 1). Not threads: liblinear's
        random generator is global to the process, so threads would make the fit irreproducible.

    Attributes
    ----------
    classes_ : (n_classes,) — sorted labels. present_ : (n_classes,) bool — seen in training.
    coef_ : (n_classes, n_features) float64; intercept_ : (n_classes,) — SVM hyperplanes, 0 if absent.
    calibration_ : (n_classes, 2) float64 — (A, B) per class, NaN if absent.
    n_iter_ : int — liblinear iterations of the final SVM fit (the slowest class).
    n_iter_per_class_ : (n_present,) int or None — per class with ``per_class``.
    """

    def __init__(
        self,
        C=1.0,
        classes=None,
        calibration_cv=None,
        smooth_targets=True,
        dual="auto",
        tol=1e-4,
        max_iter=1000,
        random_state=None,
        per_class=True,
        n_jobs=None,
    ):
        self.C = C
        self.classes = classes
        self.calibration_cv = calibration_cv
        self.smooth_targets = smooth_targets
        self.dual = dual
        self.tol = tol
        self.max_iter = max_iter
        self.random_state = random_state
        self.per_class = per_class
        self.n_jobs = n_jobs

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.sparse = True
        return tags

    def _svm(self):
        return LinearSVC(
            C=self.C,
            dual=self.dual,
            tol=self.tol,
            max_iter=self.max_iter,
            random_state=self.random_state,
        )

    def _fit_hyperplanes(self, X, y, labels, bar: bool = False):
        """SVMs on (X, y); return (len(labels), d) weights, (len(labels),) biases, iterations per class."""
        if self.per_class and len(labels) > 2:
            from joblib import Parallel, delayed

            from models.progress import progress

            jobs = (delayed(_fit_binary)(self._svm(), X, y == c) for c in labels)
            out = Parallel(n_jobs=self.n_jobs, return_as="generator")(jobs)
            res = list(progress(out, total=len(labels), desc="fit svm", unit="class") if bar else out)
            W = np.vstack([r[0] for r in res])
            b = np.concatenate([r[1] for r in res])
            iters = np.array([r[2] for r in res])
            slow = labels[iters >= self.max_iter]
            if slow.size:
                warnings.warn(f"liblinear did not converge in max_iter={self.max_iter} passes for classes "
                              f"{slow.tolist()}; raise max_iter or tol", ConvergenceWarning, stacklevel=3)
            return W, b, iters
        svm = self._svm().fit(X, y)
        W, b = svm.coef_, svm.intercept_
        if len(labels) == 2:  # liblinear returns one hyperplane for two classes (positive = labels[1])
            W, b = np.vstack([-W, W]), np.concatenate([-b, b])
        return W, b, np.atleast_1d(svm.n_iter_)

    def fit(self, X, y):
        """Fit on ``X`` (n, n_features) float and labels ``y`` (n,); return self."""
        if not (isinstance(self.C, numbers.Real) and self.C > 0):
            raise ValueError(f"C={self.C!r}: expected a float > 0")
        cv = self.calibration_cv
        if cv is not None and not (isinstance(cv, numbers.Integral) and cv >= 2):
            raise ValueError(f"calibration_cv={cv!r}: expected None or an int >= 2")
        X, y = _validate_data(self, X, y, dtype=np.float64, accept_sparse="csr")
        check_classification_targets(y)
        present = np.unique(y)
        if self.classes is None:
            classes = present
        else:
            classes = np.unique(np.asarray(list(self.classes)))
            unknown = np.setdiff1d(present, classes)
            if unknown.size:
                raise ValueError(f"y: labels {unknown.tolist()} are not in classes={classes.tolist()}")
        self.classes_ = classes
        self.present_ = np.isin(classes, present)
        cols = np.flatnonzero(self.present_)  # positions of the present labels in classes_
        n_classes, d = len(classes), X.shape[1]
        self.coef_ = np.zeros((n_classes, d))
        self.intercept_ = np.zeros(n_classes)
        self.calibration_ = np.full((n_classes, 2), np.nan)
        if len(present) == 1:  # nothing to separate: that label always, with probability 1
            self.calibration_[cols[0]] = (0.0, -np.inf)
            self.n_iter_ = 0
            self.n_iter_per_class_ = None
            return self

        W, b, iters = self._fit_hyperplanes(X, y, present, bar=True)
        self.n_iter_ = int(np.max(iters))
        self.n_iter_per_class_ = iters if self.per_class and len(present) > 2 else None
        self.coef_[cols], self.intercept_[cols] = W, b
        if cv is None:
            F = X @ W.T + b  # (n, n_present) training decisions
        else:
            F = np.full((X.shape[0], len(present)), np.nan)
            folds = StratifiedKFold(n_splits=cv, shuffle=True, random_state=self.random_state)
            for tr, te in folds.split(X, y):
                fold_labels = np.unique(y[tr])
                if len(fold_labels) < 2:
                    continue
                Wf, bf, _ = self._fit_hyperplanes(X[tr], y[tr], fold_labels)
                F[np.ix_(te, np.searchsorted(present, fold_labels))] = X[te] @ Wf.T + bf
        for j, label in enumerate(present):
            ok = ~np.isnan(F[:, j])  # a class missing from a fold's training part has no decision there
            self.calibration_[cols[j]] = fit_logistic_irls(F[ok, j], y[ok] == label, smooth=self.smooth_targets)
        return self

    def _rows(self, X):
        """scikit-learn's input checks (sparse CSR accepted) before ``CalibratedSVMModel``'s maths."""
        check_is_fitted(self, "coef_")
        return _validate_data(self, X, reset=False, dtype=np.float64, accept_sparse="csr")
