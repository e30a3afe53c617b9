"""Relevance Vector Machine regression (sparse Bayesian learning, Tipping 2001).

The model is ``y = sum_i w_i k(x, x_i) + b + noise`` with a zero-mean Gaussian prior
``w_i ~ N(0, 1/alpha_i)`` per basis function (ARD); maximising the marginal likelihood over the
alphas drives most of them to infinity, and the training points that survive are the relevance
vectors. We use the fast sequential algorithm of Tipping & Faul (2003, "Fast marginal likelihood
maximisation for sparse Bayesian models"): start from one basis function, and at each step take the
single add / re-estimate / delete that increases the marginal likelihood most, with rank-one updates
of the posterior. The posterior is only ever over the m active basis functions, so a step costs
O(n * m) (plus O(n^2) to add a basis) rather than O(n^3). Memory is the (n, n) kernel matrix, fine
for the orientation regressor (the paper trains on 100 frames; n=2000 is 32 MB). Fit times are in
the README (``bench/bench_train.py``).

Why our own and not a dependency (each was tried on this machine): ``fastrvm``
is single-output only and at defaults its noise estimate collapses (n=2000: > 25 min, ~all vectors
kept); ``sklearn-rvm`` fails estimator checks, is barely sparse and pickles the whole kernel (211 MB
at n=2000); scikit-learn's ``ARDRegression`` on a kernel matrix inverts the full basis every
iteration. This one is ~300 lines of numpy/scipy, keeps ``models`` light, and is multi-output. Its prediction (the
kernel expansion over the relevance vectors) is ``models.estimators.predictors.RVRModel``, which ``RVR``
subclasses and the pose runtime loads without scikit-learn.

Multi-output: the k outputs share one set of relevance vectors, one alpha per basis function and one
noise level (the multivariate RVM of Thayananthan et al. 2006), after each output is standardised to
zero mean and unit variance. Why shared: our targets (the 3 PCA coefficients of an orientation's
sin/cos) are one quantity seen from one descriptor, so the same training poses are informative for
all of them; a shared set fits once instead of k times and predicts with one kernel evaluation.
The per-basis update then uses the summed quality ``Q_i = sum_k q_ik^2``:
``alpha_i = k s_i^2 / (Q_i - k s_i)`` if ``Q_i > k s_i``, else the basis is pruned.
"""

from __future__ import annotations

import contextlib
import numbers
import warnings

import numpy as np
from scipy import linalg
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.exceptions import ConvergenceWarning
from sklearn.utils.validation import check_is_fitted

from models.estimators.predictors import RVRModel
from models.progress import progress

try:  # a scikit-learn dependency; optional so that a missing copy only costs speed
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover
    threadpool_limits = None

try:  # scikit-learn >= 1.6
    from sklearn.utils.validation import validate_data as _validate_data
except ImportError:  # pragma: no cover - older scikit-learn
    def _validate_data(est, *args, **kwargs):
        return est._validate_data(*args, **kwargs)

__all__ = ["RVR"]

_TINY = 1e-12


class RVR(RegressorMixin, BaseEstimator, RVRModel):
    """Relevance Vector Machine regressor with ARD over kernel basis functions plus a bias.

    Parameters
    ----------
    kernel : {"rbf", "linear"}
        Basis functions ``k(x, x_i)`` centred on the training points.
    gamma : "scale", "auto" or float > 0
        RBF width. "scale": ``1 / (n_features * X.var())`` (as in ``SVC``); "auto": ``1 / n_features``.
    noise : "learn" or float > 0
        Noise variance in units of the standardised targets (``var(y) == 1``). "learn" re-estimates it
        every few steps; a float fixes it, which is faster and the cure when the learnt noise
        collapses on nearly noise-free data.
    min_noise : float > 0
        Floor on the learnt noise variance (standardised units, so 1e-3 is a noise std of ~3% of
        std(y)). Without it, on near noise-free targets the noise estimate collapses and nearly every
        training point becomes a relevance vector; the floor trades that for sparsity.
    alpha_threshold : float
        A basis function whose re-estimated precision exceeds this is pruned (its weight is ~0).
    max_iter : int
        Maximum number of sequential add / re-estimate / delete steps.
    tol : float
        Converged when the best single add / re-estimate / delete would raise the log marginal
        likelihood (summed over outputs) by less than ``tol`` nats, and, when learning the noise,
        ``|delta log beta| < tol``. The sequential algorithm has a long tail of tiny basis swaps;
        stopping on the gain rather than on ``|delta log alpha|`` cuts it without hurting the fit.
    fit_intercept : bool
        Include a constant basis function (the bias), itself subject to ARD.

    Attributes
    ----------
    relevance_vectors_ : (m, n_features) float64 — the training inputs that kept a kernel basis.
    relevance_indices_ : (m,) int — their rows in the training ``X``.
    n_relevance_vectors_ : int — ``m`` (the bias is not counted).
    coef_ : (m,) or (m, k) float64 — kernel weights in target units.
    intercept_ : float or (k,) float64 — target mean plus the bias weight.
    alpha_ : (m_active,) float64 — ARD precisions (standardised units), bias last if kept.
    sigma_ : (m_active, m_active) float64 — posterior weight covariance (standardised targets).
    noise_variance_ : float or (k,) float64 — noise variance in target units.
    n_iter_ : int; converged_ : bool.
    """

    def __init__(
        self,
        kernel="rbf",
        gamma="scale",
        noise="learn",
        min_noise=1e-3,
        alpha_threshold=1e12,
        max_iter=3000,
        tol=1e-2,
        fit_intercept=True,
    ):
        self.kernel = kernel
        self.gamma = gamma
        self.noise = noise
        self.min_noise = min_noise
        self.alpha_threshold = alpha_threshold
        self.max_iter = max_iter
        self.tol = tol
        self.fit_intercept = fit_intercept

    # ------------------------------------------------------------------ helpers
    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.multi_output = True
        tags.target_tags.single_output = True
        return tags

    def _more_tags(self):  # scikit-learn < 1.6
        return {"multioutput": True}

    def _check_params(self):
        if self.kernel not in ("rbf", "linear"):
            raise ValueError(f"kernel={self.kernel!r}: expected 'rbf' or 'linear'")
        if not (self.gamma in ("scale", "auto") or (isinstance(self.gamma, numbers.Real) and self.gamma > 0)):
            raise ValueError(f"gamma={self.gamma!r}: expected 'scale', 'auto' or a float > 0")
        if not (self.noise == "learn" or (isinstance(self.noise, numbers.Real) and self.noise > 0)):
            raise ValueError(f"noise={self.noise!r}: expected 'learn' or a float > 0")
        if not (isinstance(self.min_noise, numbers.Real) and self.min_noise > 0):
            raise ValueError(f"min_noise={self.min_noise!r}: expected a float > 0")
        if not (isinstance(self.max_iter, numbers.Integral) and self.max_iter >= 1):
            raise ValueError(f"max_iter={self.max_iter!r}: expected an int >= 1")
        if not (isinstance(self.tol, numbers.Real) and self.tol > 0):
            raise ValueError(f"tol={self.tol!r}: expected a float > 0")
        if not (isinstance(self.alpha_threshold, numbers.Real) and self.alpha_threshold > 0):
            raise ValueError(f"alpha_threshold={self.alpha_threshold!r}: expected a float > 0")

    # ------------------------------------------------------------------ fit
    def fit(self, X, y):
        """Fit on ``X`` (n, n_features) and ``y`` (n,) or (n, k); return self."""
        self._check_params()
        X, y = _validate_data(self, X, y, multi_output=True, y_numeric=True, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        single = y.ndim == 1
        Y = y[:, None] if single else y
        n, d = X.shape
        if self.gamma == "scale":
            var = X.var()
            self.gamma_ = 1.0 / (d * var) if var > 0 else 1.0
        elif self.gamma == "auto":
            self.gamma_ = 1.0 / d
        else:
            self.gamma_ = float(self.gamma)

        self.y_mean_ = Y.mean(axis=0)
        y_std = Y.std(axis=0)
        self.y_std_ = np.where(y_std > 0, y_std, 1.0)
        T = (Y - self.y_mean_) / self.y_std_  # (n, k) standardised targets

        Phi = self._kernel(X, X)  # (n, n) -> (n, M) with the bias column
        if self.fit_intercept:
            Phi = np.hstack([Phi, np.ones((n, 1))])
        learn_noise = self.noise == "learn"
        max_beta = 1.0 / float(self.min_noise) if learn_noise else np.inf
        beta0 = min(100.0, max_beta) if learn_noise else 1.0 / float(self.noise)  # noise std 0.1 std(y)
        # The sequential steps work on (M,) vectors and (m, m) matrices: BLAS threads only add
        # overhead there, and on a loaded 2-core machine they made the fit 5x slower.
        limit = threadpool_limits(limits=1, user_api="blas") if threadpool_limits else contextlib.nullcontext()
        with limit:
            idx, w, sigma, alpha, beta, n_iter, converged = _sparse_bayes(
                Phi, T, beta0, learn_noise, max_beta, self.alpha_threshold, self.max_iter, self.tol
            )
        self.n_iter_, self.converged_ = n_iter, converged
        if not converged:
            warnings.warn(
                f"RVR did not converge in {self.max_iter} steps; raise max_iter or fix the noise",
                ConvergenceWarning,
                stacklevel=2,
            )

        # Order: kernel bases by training index, bias last.
        order = np.argsort(idx, kind="stable")
        idx, w, alpha = idx[order], w[order], alpha[order]
        sigma = sigma[np.ix_(order, order)]
        is_kernel = idx < n
        self.relevance_indices_ = idx[is_kernel]
        self.relevance_vectors_ = X[self.relevance_indices_].copy()
        self.n_relevance_vectors_ = int(is_kernel.sum())
        self.alpha_ = alpha
        self.sigma_ = sigma
        self.beta_ = beta
        self._bias_active = bool((~is_kernel).any())
        bias_w = w[~is_kernel].sum(axis=0)  # (k,) zero when the bias was pruned
        self._w = w  # (m_active, k) weights for standardised targets, basis in fit order
        coef = w[is_kernel] * self.y_std_
        intercept = self.y_mean_ + bias_w * self.y_std_
        noise_var = self.y_std_**2 / beta
        self.coef_ = coef[:, 0] if single else coef
        self.intercept_ = float(intercept[0]) if single else intercept
        self.noise_variance_ = float(noise_var[0]) if single else noise_var
        self._single_output = single
        return self

    def predict(self, X, return_std=False):
        """Posterior mean (n,) or (n, k); with ``return_std`` also the predictive std, same shape
        (``RVRModel.predict``, after scikit-learn's input checks)."""
        check_is_fitted(self, "relevance_vectors_")
        return super().predict(_validate_data(self, X, reset=False, dtype=np.float64), return_std=return_std)


def _sparse_bayes(Phi, T, beta, learn_noise, max_beta, alpha_threshold, max_iter, tol):
    """Tipping & Faul (2003) sequential sparse Bayesian learning, k outputs sharing alphas and noise.

    Phi: (n, M) candidate basis; T: (n, k) targets. Returns the active basis indices (m,), weights
    (m, k), posterior covariance (m, m) and alphas (m,) for the *unnormalised* basis, beta, the number
    of steps and whether it converged. Notation follows the paper: S, Q are the sparsity / quality
    factors of every candidate given the current model; s, q the same with the candidate left out.
    """
    n, M = Phi.shape
    K = T.shape[1]
    norms = np.sqrt((Phi**2).sum(axis=0))
    norms[norms == 0] = 1.0
    Phi = Phi / norms  # unit columns: diag(Phi^T Phi) == 1, better conditioned updates
    PhiT = Phi.T @ T  # (M, k)

    # Start from the basis function best aligned with the targets.
    i0 = int(np.argmax((PhiT**2).sum(axis=1)))
    s0, Q0 = beta, beta**2 * (PhiT[i0] ** 2).sum()
    idx = [i0]
    alpha = np.array([K * s0**2 / max(Q0 - K * s0, 1e-6 * K * s0)])
    C = Phi.T @ Phi[:, [i0]]  # (M, m): Phi^T phi_j for the active j

    def full_stats(alpha, C, beta):
        ia = np.asarray(idx)
        H = np.diag(alpha) + beta * C[ia]
        L = linalg.cho_factor(H, lower=True)
        Sigma = linalg.cho_solve(L, np.eye(len(ia)))
        Mu = beta * Sigma @ PhiT[ia]
        CS = C @ Sigma
        S = beta - beta**2 * np.einsum("ij,ij->i", CS, C)
        Q = beta * PhiT - beta * (C @ Mu)
        return Sigma, Mu, S, Q

    Sigma, Mu, S, Q = full_stats(alpha, C, beta)
    active = np.zeros(M, dtype=bool)
    active[i0] = True
    pos = np.full(M, -1)
    pos[i0] = 0
    converged = False
    beta_every, since_beta = 5, 0
    n_iter = 0
    bar = progress(total=max_iter, desc="fit rvm", unit="step")
    for n_iter in range(1, max_iter + 1):  # noqa: B007 - n_iter is reported after the loop
        bar.update(1)
        if n_iter % 50 == 0:
            bar.set_postfix(basis=len(idx), refresh=False)
        # s, q: candidate i left out of the model (for inactive ones that is S, Q themselves).
        s, q = S.copy(), Q.copy()
        ia = np.asarray(idx)
        a_act = alpha
        denom = np.maximum(a_act - S[ia], _TINY)
        s[ia] = a_act * S[ia] / denom
        q[ia] = (a_act / denom)[:, None] * Q[ia]
        Qs = (q**2).sum(axis=1)
        theta = Qs - K * s
        relevant = theta > 0
        new_alpha = np.where(relevant, K * s**2 / np.maximum(theta, _TINY), np.inf)
        relevant &= new_alpha < alpha_threshold

        def ell(a, s, Qs):
            return 0.5 * (-K * np.log1p(s / a) + Qs / (a + s))

        old_alpha = np.full(M, np.inf)
        old_alpha[ia] = alpha
        dL = np.full(M, -np.inf)
        add = relevant & ~active
        dL[add] = ell(new_alpha[add], s[add], Qs[add])
        reest = relevant & active
        dL[reest] = ell(new_alpha[reest], s[reest], Qs[reest]) - ell(old_alpha[reest], s[reest], Qs[reest])
        delete = ~relevant & active
        if len(idx) > 1:
            dL[delete] = -ell(old_alpha[delete], s[delete], Qs[delete])
        else:
            delete[:] = False

        i = int(np.argmax(dL))
        if not dL[i] > tol:  # no step gains tol nats (also true when nothing can be added/deleted)
            if not learn_noise:
                converged = True
                break
            beta_new = _update_beta(Phi, T, idx, Mu, Sigma, alpha, n, K, max_beta)
            if abs(np.log(beta_new / beta)) < tol:
                converged = True
                break
            beta = beta_new
            Sigma, Mu, S, Q = full_stats(alpha, C, beta)
            since_beta = 0
            continue

        if add[i]:
            a_i = new_alpha[i]
            c_new = Phi.T @ Phi[:, i]  # (M,)
            Sii = 1.0 / (a_i + S[i])
            mu_i = Sii * Q[i]  # (k,)
            comm = Sigma @ c_new[ia]  # (m,)  Sigma Phi_a^T phi_i
            off = -beta * Sii * comm
            m = len(idx)
            Sig = np.empty((m + 1, m + 1))
            Sig[:m, :m] = Sigma + beta**2 * Sii * np.outer(comm, comm)
            Sig[:m, m] = off
            Sig[m, :m] = off
            Sig[m, m] = Sii
            Sigma = Sig
            Mu = np.vstack([Mu - beta * np.outer(comm, mu_i), mu_i])
            e_proj = beta * c_new - beta**2 * (C @ comm)  # beta phi_m^T e_i
            S = S - Sii * e_proj**2
            Q = Q - np.outer(e_proj, mu_i)
            C = np.hstack([C, c_new[:, None]])
            idx.append(i)
            alpha = np.append(alpha, a_i)
            active[i] = True
            pos[i] = m
        elif reest[i]:
            j = pos[i]
            Sj = Sigma[:, j].copy()
            muj = Mu[j].copy()
            kappa = 1.0 / (Sigma[j, j] + 1.0 / (new_alpha[i] - alpha[j]))
            Sigma = Sigma - kappa * np.outer(Sj, Sj)
            Mu = Mu - kappa * np.outer(Sj, muj)
            tmp = beta * (C @ Sj)
            S = S + kappa * tmp**2
            Q = Q + kappa * np.outer(tmp, muj)
            alpha[j] = new_alpha[i]
        else:  # delete
            j = pos[i]
            Sj = Sigma[:, j].copy()
            Sjj = Sj[j]
            muj = Mu[j].copy()
            Sigma = Sigma - np.outer(Sj, Sj) / Sjj
            Mu = Mu - np.outer(Sj, muj) / Sjj
            tmp = beta * (C @ Sj)
            S = S + tmp**2 / Sjj
            Q = Q + np.outer(tmp, muj) / Sjj
            keep = np.arange(len(idx)) != j
            Sigma = Sigma[np.ix_(keep, keep)]
            Mu = Mu[keep]
            C = C[:, keep]
            alpha = alpha[keep]
            del idx[j]
            active[i] = False
            pos[:] = -1
            pos[np.asarray(idx)] = np.arange(len(idx))

        since_beta += 1
        if since_beta >= beta_every:
            # Re-estimate the noise (if learnt) and refresh the posterior from scratch, which also
            # clears the round-off that rank-one updates accumulate.
            if learn_noise:
                beta = _update_beta(Phi, T, idx, Mu, Sigma, alpha, n, K, max_beta)
            Sigma, Mu, S, Q = full_stats(alpha, C, beta)
            since_beta = 0
            beta_every = min(beta_every + 1, 25) if not learn_noise else beta_every

    bar.close()
    Sigma, Mu, S, Q = full_stats(alpha, C, beta)
    ia = np.asarray(idx)
    scale = norms[ia]
    return ia, Mu / scale[:, None], Sigma / np.outer(scale, scale), alpha * scale**2, beta, n_iter, converged


def _update_beta(Phi, T, idx, Mu, Sigma, alpha, n, K, max_beta):
    """EM / MacKay noise precision shared by the k outputs: ``K (n - sum gamma) / ||T - Phi Mu||^2``."""
    resid = T - Phi[:, idx] @ Mu
    gamma = 1.0 - alpha * np.diag(Sigma)
    dof = max(n - gamma.sum(), 1e-6)
    return float(min(K * dof / max((resid**2).sum(), _TINY), max_beta))
