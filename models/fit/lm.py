"""The numpy Levenberg-Marquardt loop the refinement, the shape fit and the subject's skeleton share."""

from __future__ import annotations

import numpy as np

__all__ = ["levenberg_marquardt"]


def levenberg_marquardt(fun, jac, x0, iterations: int, lam: float = 1e-3, rtol: float = 1e-3):
    """(x, cost) after at most ``iterations`` Jacobians of Levenberg-Marquardt (Marquardt's diagonal scaling)
    on residuals ``fun(x)``; ``jac(x)`` returns (residuals, Jacobian). Stops when a step gains < rtol.

    Own loop rather than scipy's ``least_squares``: its trf step takes an SVD of the (~1400 x 66)
    Jacobian, 7 ms a step on one core, where the 66 x 66 normal equations cost microseconds."""
    x = np.asarray(x0, dtype=np.float64).copy()
    r = fun(x)
    cost = 0.5 * float(r @ r)
    for _ in range(iterations):
        r, J = jac(x)
        A = J.T @ J
        g = J.T @ r
        d = np.diag(A).copy() + 1e-9
        for _ in range(6):
            try:
                step = np.linalg.solve(A + lam * np.diag(d), -g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            r_new = fun(x + step)
            c_new = 0.5 * float(r_new @ r_new)
            if c_new < cost:
                break
            lam *= 4.0
        else:
            return x, cost
        gain = (cost - c_new) / max(cost, 1e-300)
        x, cost, lam = x + step, c_new, max(lam / 3.0, 1e-7)
        if gain < rtol:
            break
    return x, cost
