"""Compiled skeleton-fit residuals and MINPACK's Levenberg-Marquardt (``models.fit.skeleton_fit``).

Why our own solver and not scipy's ``least_squares(method="lm")``: the fit's problems are small and take
~10 iterations, so scipy's per-call machinery and the Python callbacks cost as much as the algebra; here
the solver, its forward-difference Jacobian and the residuals are one compiled call, the same algorithm
in the same order of operations.
"""

from __future__ import annotations

import math

import numpy as np

from models._jit import njit
from models.fit._kinematics_kernels import _bone_rotation, _chain, _local_rotations
from models.hull._distance_kernels import hull_outside


@njit(cache=True)
def fit_residuals(params, stack, part_refs, part_w, centres, sw, cyl_refs, pairs, radii, frames, limits, ref,
                  a3, a4, damp, intersect, with_limits):
    """``SkeletonFitter._residuals`` for a batch (B, N_PARAMS) whose kinematics ``stack`` (B, 62, 3) is
    known: the same terms, in the same order, with the same operation order per value.

    Data: part p's target is part_w[p, 0] stack[part_refs[p, 0]] + part_w[p, 1] stack[part_refs[p, 1]]
    (weights 1 / 0, or 0.5 / 0.5: exactly the averaging matrix product, whose other terms are zeros).
    Intersection: closest points of the cylinder axes (``skeleton_fit._closest_params``), hinge on the
    tapered radii; limits: hinge on each bone's (flexion, abduction, twist); damping on the bones."""
    B = stack.shape[0]
    P = part_refs.shape[0]
    F = ref.shape[0]
    NP = pairs.shape[0] if intersect else 0
    NL = 3 * F if with_limits else 0
    out = np.empty((B, 3 * P + NP + NL + 3 * F))
    for b in range(B):
        for p in range(P):
            k1, k2 = part_refs[p, 0], part_refs[p, 1]
            for a in range(3):
                v = part_w[p, 0] * stack[b, k1, a] + part_w[p, 1] * stack[b, k2, a]
                out[b, 3 * p + a] = (v - centres[p, a]) * sw[p]
        o = 3 * P
        for q in range(NP):
            i, j = pairs[q, 0], pairs[q, 1]
            p1, q1 = stack[b, cyl_refs[i, 0]], stack[b, cyl_refs[i, 1]]
            p2, q2 = stack[b, cyl_refs[j, 0]], stack[b, cyl_refs[j, 1]]
            # (scalars, not 3-vectors: no allocation per pair; the same operations)
            d10, d11, d12 = q1[0] - p1[0], q1[1] - p1[1], q1[2] - p1[2]
            d20, d21, d22 = q2[0] - p2[0], q2[1] - p2[1], q2[2] - p2[2]
            r0, r1, r2 = p1[0] - p2[0], p1[1] - p2[1], p1[2] - p2[2]
            d1 = (d10, d11, d12)
            d2 = (d20, d21, d22)
            aa = (d10 * d10 + d11 * d11 + d12 * d12) + 1e-12
            e = (d20 * d20 + d21 * d21 + d22 * d22) + 1e-12
            f = d20 * r0 + d21 * r1 + d22 * r2
            c = d10 * r0 + d11 * r1 + d12 * r2
            bb = d10 * d20 + d11 * d21 + d12 * d22
            den = aa * e - bb * bb
            s = min(max((bb * f - c * e) / max(den, 1e-12), 0.0), 1.0) if den > 1e-12 else 0.0
            t = (bb * s + f) / e
            t_c = min(max(t, 0.0), 1.0)
            if t != t_c:
                s = min(max((bb * t_c - c) / aa, 0.0), 1.0)
            dist2 = 0.0
            for a in range(3):
                g = p1[a] + s * d1[a] - p2[a] - t_c * d2[a]
                dist2 += g * g
            R1 = radii[i, 0] + s * (radii[i, 1] - radii[i, 0])
            R2 = radii[j, 0] + t_c * (radii[j, 1] - radii[j, 0])
            out[b, o + q] = a3 * max(0.0, R1 + R2 - math.sqrt(dist2))
        o += NP
        for n in range(F if with_limits else 0):
            for i in range(3):
                comp = 0.0
                for j in range(3):
                    comp += frames[n, i, j] * params[b, 6 + 3 * n + j]
                over = max(0.0, comp - limits[n, i, 1]) + max(0.0, limits[n, i, 0] - comp)
                out[b, o + 3 * n + i] = a4 * over
        o += NL
        for n in range(F):
            for j in range(3):
                out[b, o + 3 * n + j] = damp * (params[b, 6 + 3 * n + j] - ref[n, j])
    return out

# -- Levenberg-Marquardt: MINPACK's lmder (Moré 1978, as scipy's ``least_squares(method="lm")`` runs it) -----
# The fit's problems are small (<= 224 residuals x 66 parameters) and take ~10 iterations, so scipy's
# per-call machinery and the Python callbacks cost as much as the algebra; here the solver, its
# forward-difference Jacobian and the residuals are one compiled call. Same algorithm, same order of
# operations (``a`` (m, n) is MINPACK's fjac).

_EPSMCH = 2.220446049250313e-16
_DWARF = 2.2250738585072014e-308


@njit(cache=True)
def _enorm(x):
    """MINPACK's enorm: the Euclidean norm, summed in three magnitude ranges against over/underflow."""
    rdwarf, rgiant = 3.834e-20, 1.304e19
    s1 = s2 = s3 = x1max = x3max = 0.0
    n = x.shape[0]
    agiant = rgiant / n
    for i in range(n):
        xabs = abs(x[i])
        if xabs > rdwarf and xabs < agiant:
            s2 += xabs * xabs
        elif xabs > rdwarf:
            if xabs > x1max:
                s1 = 1.0 + s1 * (x1max / xabs) ** 2
                x1max = xabs
            else:
                s1 += (xabs / x1max) ** 2
        else:
            if xabs > x3max:
                s3 = 1.0 + s3 * (x3max / xabs) ** 2
                x3max = xabs
            elif xabs != 0.0:
                s3 += (xabs / x3max) ** 2
    if s1 != 0.0:
        return x1max * math.sqrt(s1 + (s2 / x1max) / x1max)
    if s2 != 0.0:
        if s2 >= x3max:
            return math.sqrt(s2 * (1.0 + (x3max / s2) * (x3max * s2)))
        return math.sqrt(x3max * ((s2 / x3max) + (x3max * s2)))
    return x3max * math.sqrt(s3)


@njit(cache=True)
def _qrfac(a, ipvt, rdiag, acnorm, wa, s):
    """MINPACK qrfac with column pivoting on a (m, n): Householder QR in place. The dot products of
    column j with every later column run together (i outer, column inner: each sum still adds its
    terms in MINPACK's order, so the loops vectorise across columns without changing a bit)."""
    m, n = a.shape
    for j in range(n):
        acnorm[j] = _enorm(a[:, j])
        rdiag[j] = acnorm[j]
        wa[j] = rdiag[j]
        ipvt[j] = j
    for j in range(min(m, n)):
        kmax = j
        for k in range(j, n):
            if rdiag[k] > rdiag[kmax]:
                kmax = k
        if kmax != j:
            for i in range(m):
                temp = a[i, j]
                a[i, j] = a[i, kmax]
                a[i, kmax] = temp
            rdiag[kmax] = rdiag[j]
            wa[kmax] = wa[j]
            k = ipvt[j]
            ipvt[j] = ipvt[kmax]
            ipvt[kmax] = k
        ajnorm = _enorm(a[j:, j])
        if ajnorm != 0.0:
            if a[j, j] < 0.0:
                ajnorm = -ajnorm
            for i in range(j, m):
                a[i, j] = a[i, j] / ajnorm
            a[j, j] = a[j, j] + 1.0
            # (slices from 0: indices the compiler knows are not negative, so it vectorises)
            nk = n - j - 1
            sk = s[j + 1:]
            sk[:] = 0.0
            for i in range(j, m):
                aij = a[i, j]
                row = a[i, j + 1:]
                for u in range(nk):
                    sk[u] = sk[u] + aij * row[u]
            ajj = a[j, j]
            for u in range(nk):
                sk[u] = sk[u] / ajj
            for i in range(j, m):
                aij = a[i, j]
                row = a[i, j + 1:]
                for u in range(nk):
                    row[u] = row[u] - sk[u] * aij
            for k in range(j + 1, n):
                if rdiag[k] != 0.0:
                    temp = a[j, k] / rdiag[k]
                    rdiag[k] = rdiag[k] * math.sqrt(max(0.0, 1.0 - temp * temp))
                    if 0.05 * (rdiag[k] / wa[k]) ** 2 <= _EPSMCH:
                        rdiag[k] = _enorm(a[j + 1:, k])
                        wa[k] = rdiag[k]
        rdiag[j] = -ajnorm


@njit(cache=True)
def _qrsolv(r, ipvt, diag, qtb, x, sdiag, wa):
    """MINPACK qrsolv: solve (J; D) x ~ (b; 0) given the QR of J (r (>= n, n), MINPACK's layout)."""
    n = diag.shape[0]
    for j in range(n):
        for i in range(j, n):
            r[i, j] = r[j, i]
        x[j] = r[j, j]
        wa[j] = qtb[j]
    for j in range(n):
        l = ipvt[j]
        if diag[l] != 0.0:
            for k in range(j, n):
                sdiag[k] = 0.0
            sdiag[j] = diag[l]
            qtbpj = 0.0
            for k in range(j, n):
                if sdiag[k] == 0.0:
                    continue
                if abs(r[k, k]) < abs(sdiag[k]):
                    cotan = r[k, k] / sdiag[k]
                    sin = 0.5 / math.sqrt(0.25 + 0.25 * cotan * cotan)
                    cos = sin * cotan
                else:
                    tan = sdiag[k] / r[k, k]
                    cos = 0.5 / math.sqrt(0.25 + 0.25 * tan * tan)
                    sin = cos * tan
                r[k, k] = cos * r[k, k] + sin * sdiag[k]
                temp = cos * wa[k] + sin * qtbpj
                qtbpj = -sin * wa[k] + cos * qtbpj
                wa[k] = temp
                for i in range(k + 1, n):
                    temp = cos * r[i, k] + sin * sdiag[i]
                    sdiag[i] = -sin * r[i, k] + cos * sdiag[i]
                    r[i, k] = temp
        sdiag[j] = r[j, j]
        r[j, j] = x[j]
    nsing = n
    for j in range(n):
        if sdiag[j] == 0.0 and nsing == n:
            nsing = j
        if nsing < n:
            wa[j] = 0.0
    for k in range(nsing):
        j = nsing - k - 1
        t = 0.0
        for i in range(j + 1, nsing):
            t = t + r[i, j] * wa[i]
        wa[j] = (wa[j] - t) / sdiag[j]
    for j in range(n):
        x[ipvt[j]] = wa[j]


@njit(cache=True)
def _lmpar(r, ipvt, diag, qtb, delta, par, x, sdiag, wa1, wa2):
    """MINPACK lmpar: the Levenberg-Marquardt parameter for the trust radius delta; x the step."""
    n = diag.shape[0]
    nsing = n
    for j in range(n):
        wa1[j] = qtb[j]
        if r[j, j] == 0.0 and nsing == n:
            nsing = j
        if nsing < n:
            wa1[j] = 0.0
    for k in range(nsing):
        j = nsing - k - 1
        wa1[j] = wa1[j] / r[j, j]
        temp = wa1[j]
        for i in range(j):
            wa1[i] = wa1[i] - r[i, j] * temp
    for j in range(n):
        x[ipvt[j]] = wa1[j]
    it = 0
    for j in range(n):
        wa2[j] = diag[j] * x[j]
    dxnorm = _enorm(wa2)
    fp = dxnorm - delta
    if fp <= 0.1 * delta:
        return 0.0
    parl = 0.0
    if nsing >= n:
        for j in range(n):
            l = ipvt[j]
            wa1[j] = diag[l] * (wa2[l] / dxnorm)
        for j in range(n):
            t = 0.0
            for i in range(j):
                t = t + r[i, j] * wa1[i]
            wa1[j] = (wa1[j] - t) / r[j, j]
        temp = _enorm(wa1)
        parl = ((fp / delta) / temp) / temp
    for j in range(n):
        t = 0.0
        for i in range(j + 1):
            t = t + r[i, j] * qtb[i]
        wa1[j] = t / diag[ipvt[j]]
    gnorm = _enorm(wa1)
    paru = gnorm / delta
    if paru == 0.0:
        paru = _DWARF / min(delta, 0.1)
    par = max(par, parl)
    par = min(par, paru)
    if par == 0.0:
        par = gnorm / dxnorm
    while True:
        it += 1
        if par == 0.0:
            par = max(_DWARF, 0.001 * paru)
        temp = math.sqrt(par)
        for j in range(n):
            wa1[j] = temp * diag[j]
        _qrsolv(r, ipvt, wa1, qtb, x, sdiag, wa2)
        for j in range(n):
            wa2[j] = diag[j] * x[j]
        dxnorm = _enorm(wa2)
        temp = fp
        fp = dxnorm - delta
        if abs(fp) <= 0.1 * delta or (parl == 0.0 and fp <= temp and temp < 0.0) or it == 10:
            break
        for j in range(n):
            l = ipvt[j]
            wa1[j] = diag[l] * (wa2[l] / dxnorm)
        for j in range(n):
            wa1[j] = wa1[j] / sdiag[j]
            temp = wa1[j]
            for i in range(j + 1, n):
                wa1[i] = wa1[i] - r[i, j] * temp
        temp = _enorm(wa1)
        parc = ((fp / delta) / temp) / temp
        if fp > 0.0:
            parl = max(parl, par)
        if fp < 0.0:
            paru = min(paru, par)
        par = max(parl, par + parc)
    return par


@njit(cache=True)
def _fit_batch(x, base, free, h, rest_heads, offsets, parents, free_index, centres, sw, fit_args, flags):
    """Residuals (B, M) of the parameter vectors ``base`` with ``free`` set to x[0] and, when h > 0,
    one forward-difference step h on each free parameter in turn (rows 1 ..)."""
    nf = free.shape[0]
    B = nf + 1 if h > 0 else 1
    nb = rest_heads.shape[0]
    P = np.empty((B, base.shape[0]))
    for b in range(B):
        P[b] = base
        for k in range(nf):
            P[b, free[k]] = x[k]
        if b > 0:
            P[b, free[b - 1]] = x[b - 1] + h
    # ``pose_batch(P)[1]``, with each step's local rotations those of row 0 but for the one bone whose
    # parameter moved (the same Rodrigues per bone, so the same bits, at 1 sin / cos per row, not 21)
    stack = np.empty((B, 2 * nb, 3))
    rot0 = np.empty((nb, 3, 3))
    rot = np.empty((nb, 3, 3))
    G = np.empty((nb, 3, 3))
    _local_rotations(P[0], rot0, free_index)
    for b in range(B):
        rot[:] = rot0
        if b > 0 and free[b - 1] >= 3:
            o = 3 + 3 * ((free[b - 1] - 3) // 3)
            _bone_rotation(rot[0 if o == 3 else free_index[(o - 3) // 3 - 1]], P[b, o], P[b, o + 1], P[b, o + 2])
        _chain(P[b], rot, G, stack[b], rest_heads, offsets, parents)
    part_refs, part_w, cyl_refs, pairs, radii, frames, limits, ref, joint_refs, occ, pts, starts, shape, geom = \
        fit_args
    a3, a4, damp = flags[0], flags[1], flags[2]
    r = fit_residuals(P, stack, part_refs, part_w, centres, sw, cyl_refs, pairs, radii, frames, limits, ref,
                      a3, a4, damp, flags[3] != 0.0, flags[4] != 0.0)
    if flags[5] == 0.0:
        return r
    # the containment term (``SkeletonFitter._residuals``' "hull"): sqrt(alpha_hull) x metres outside
    m0, J = r.shape[1], joint_refs.shape[0]
    out = np.empty((B, m0 + J))
    out[:, :m0] = r
    for b in range(B):
        for j in range(J):
            q = joint_refs[j]
            out[b, m0 + j] = flags[5] * hull_outside(stack[b, q, 0], stack[b, q, 1], stack[b, q, 2], occ, pts,
                                                     starts, shape, geom)
    return out

@njit(cache=True)
def lm_fit(x0, base, free, rest_heads, offsets, parents, free_index, centres, sw, fit_args, flags, ftol, xtol,
           gtol, maxfev, factor, h):
    """``scipy.optimize.least_squares(fun, x0, jac, method="lm", ftol, xtol, gtol, max_nfev=maxfev)`` of the
    skeleton fit's residuals (``fit_residuals`` of ``base`` with ``free`` set to x), its Jacobian the fit's
    forward difference (step h, one batch): MINPACK's lmder with ``diag`` from the Jacobian's column norms
    (scipy's default ``x_scale="jac"``) and factor 100. Returns (x, cost = 0.5 |f|^2, nfev)."""
    n = x0.shape[0]
    x = x0.copy()
    fvec = _fit_batch(x, base, free, 0.0, rest_heads, offsets, parents, free_index, centres, sw, fit_args, flags)[0]
    m = fvec.shape[0]
    nfev = 1
    fnorm = _enorm(fvec)
    par = 0.0
    it = 1
    a = np.empty((m, n))
    ipvt = np.empty(n, np.int64)
    diag, qtf = np.empty(n), np.empty(n)
    wa1, wa2, wa3, wa4, wa5 = np.empty(n), np.empty(n), np.empty(n), np.empty(m), np.empty(n)
    delta = xnorm = 0.0
    done = False
    while not done:
        r = _fit_batch(x, base, free, h, rest_heads, offsets, parents, free_index, centres, sw, fit_args, flags)
        for i in range(m):
            for j in range(n):
                a[i, j] = (r[1 + j, i] - r[0, i]) / h
        _qrfac(a, ipvt, wa1, wa2, wa3, wa5)
        if it == 1:
            for j in range(n):
                diag[j] = wa2[j] if wa2[j] != 0.0 else 1.0
            for j in range(n):
                wa3[j] = diag[j] * x[j]
            xnorm = _enorm(wa3)
            delta = factor * xnorm
            if delta == 0.0:
                delta = factor
        for i in range(m):
            wa4[i] = fvec[i]
        for j in range(n):
            if a[j, j] != 0.0:
                s = 0.0
                for i in range(j, m):
                    s = s + a[i, j] * wa4[i]
                temp = -s / a[j, j]
                for i in range(j, m):
                    wa4[i] = wa4[i] + a[i, j] * temp
            a[j, j] = wa1[j]
            qtf[j] = wa4[j]
        gnorm = 0.0
        if fnorm != 0.0:
            for j in range(n):
                l = ipvt[j]
                if wa2[l] != 0.0:
                    s = 0.0
                    for i in range(j + 1):
                        s = s + a[i, j] * (qtf[i] / fnorm)
                    gnorm = max(gnorm, abs(s / wa2[l]))
        if gnorm <= gtol:
            break
        for j in range(n):
            diag[j] = max(diag[j], wa2[j])
        while True:
            par = _lmpar(a, ipvt, diag, qtf, delta, par, wa1, wa2, wa3, wa5)
            for j in range(n):
                wa1[j] = -wa1[j]
                wa2[j] = x[j] + wa1[j]
                wa3[j] = diag[j] * wa1[j]
            pnorm = _enorm(wa3)
            if it == 1:
                delta = min(delta, pnorm)
            f1 = _fit_batch(wa2, base, free, 0.0, rest_heads, offsets, parents, free_index, centres, sw, fit_args,
                            flags)[0]
            nfev += 1
            fnorm1 = _enorm(f1)
            actred = -1.0
            if 0.1 * fnorm1 < fnorm:
                actred = 1.0 - (fnorm1 / fnorm) ** 2
            for j in range(n):
                wa3[j] = 0.0
                temp = wa1[ipvt[j]]
                for i in range(j + 1):
                    wa3[i] = wa3[i] + a[i, j] * temp
            temp1 = _enorm(wa3) / fnorm
            temp2 = (math.sqrt(par) * pnorm) / fnorm
            prered = temp1 ** 2 + temp2 ** 2 / 0.5
            dirder = -(temp1 ** 2 + temp2 ** 2)
            ratio = 0.0
            if prered != 0.0:
                ratio = actred / prered
            if ratio <= 0.25:
                if actred >= 0.0:
                    temp = 0.5
                else:
                    temp = 0.5 * dirder / (dirder + 0.5 * actred)
                if 0.1 * fnorm1 >= fnorm or temp < 0.1:
                    temp = 0.1
                delta = temp * min(delta, pnorm / 0.1)
                par = par / temp
            elif par == 0.0 or ratio >= 0.75:
                delta = pnorm / 0.5
                par = 0.5 * par
            if ratio >= 1e-4:
                for j in range(n):
                    x[j] = wa2[j]
                    wa2[j] = diag[j] * x[j]
                fvec = f1
                xnorm = _enorm(wa2)
                fnorm = fnorm1
                it += 1
            info = 0
            if abs(actred) <= ftol and prered <= ftol and 0.5 * ratio <= 1.0:
                info = 1
            if delta <= xtol * xnorm:
                info = 2
            if (info != 0 or nfev >= maxfev or (abs(actred) <= _EPSMCH and prered <= _EPSMCH and 0.5 * ratio <= 1.0)
                    or delta <= _EPSMCH * xnorm or gnorm <= _EPSMCH):
                done = True
                break
            if ratio >= 1e-4:
                break
    cost = 0.0
    for i in range(m):
        cost += fvec[i] * fvec[i]
    return x, 0.5 * cost, nfev
