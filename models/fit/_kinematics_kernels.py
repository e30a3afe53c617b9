"""Compiled forward kinematics of the 31-bone skeleton (``models.fit.skeleton_fit``): local rotations
from the fit's parameters, the chain to world frames, a batch of poses at once, and the bone aiming that
initialises the fit. The numpy reference is ``models.body.skeleton``'s kinematics.
"""

from __future__ import annotations

import math

import numpy as np

from models._jit import njit


@njit(cache=True, inline="always")
def _bone_rotation(R, x, y, z):
    """R (3, 3) = Rodrigues of the axis-angle (x, y, z) (``models.body.rotations.rotvec_to_matrix``)."""
    th = math.sqrt(x * x + y * y + z * z)
    if th < 1e-8:
        sa = 1.0 - th * th / 6.0
        cb = 0.5 - th * th / 24.0
    else:
        sa = math.sin(th) / th
        cb = (1.0 - math.cos(th)) / (th * th)
    # R = I + sa K + cb K^2, K the cross-product matrix of (x, y, z)
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    R[0, 0] = 1.0 - cb * (yy + zz)
    R[1, 1] = 1.0 - cb * (xx + zz)
    R[2, 2] = 1.0 - cb * (xx + yy)
    R[0, 1] = -sa * z + cb * xy
    R[1, 0] = sa * z + cb * xy
    R[0, 2] = sa * y + cb * xz
    R[2, 0] = -sa * y + cb * xz
    R[1, 2] = -sa * x + cb * yz
    R[2, 1] = sa * x + cb * yz


@njit(cache=True)
def _local_rotations(prm, rot, free_index):
    """rot (31, 3, 3): identity, then each rotated bone's (root, free bones) Rodrigues of prm (N_PARAMS,)."""
    for i in range(rot.shape[0]):
        for r in range(3):
            for c in range(3):
                rot[i, r, c] = 1.0 if r == c else 0.0
    for k in range(free_index.shape[0] + 1):
        o = 3 + 3 * k
        _bone_rotation(rot[0 if k == 0 else free_index[k - 1]], prm[o], prm[o + 1], prm[o + 2])


@njit(cache=True)
def _chain(prm, rot, G, stack, rest_heads, offsets, parents):
    """World rotations G (31, 3, 3) and [heads; tails] stack (62, 3) from local rotations and the root."""
    nb = rest_heads.shape[0]
    G[0] = rot[0]
    for a in range(3):
        stack[0, a] = prm[a]
    for i in range(1, nb):
        p = parents[i]
        Gp = G[p]
        Ri = rot[i]
        for r in range(3):
            for c in range(3):
                G[i, r, c] = Gp[r, 0] * Ri[0, c] + Gp[r, 1] * Ri[1, c] + Gp[r, 2] * Ri[2, c]
        d0 = rest_heads[i, 0] - rest_heads[p, 0]
        d1 = rest_heads[i, 1] - rest_heads[p, 1]
        d2 = rest_heads[i, 2] - rest_heads[p, 2]
        for r in range(3):
            stack[i, r] = stack[p, r] + Gp[r, 0] * d0 + Gp[r, 1] * d1 + Gp[r, 2] * d2
    for i in range(nb):
        Gi = G[i]
        for r in range(3):
            stack[nb + i, r] = (stack[i, r] + Gi[r, 0] * offsets[i, 0] + Gi[r, 1] * offsets[i, 1]
                                + Gi[r, 2] * offsets[i, 2])


@njit(cache=True)
def pose_batch(params, rest_heads, offsets, parents, free_index):
    """Forward kinematics of the skeleton fit for B parameter vectors at once (the Jacobian's batch).

    params (B, 6 + 3F): root translation, root axis-angle, one axis-angle per free bone (free_index);
    rest_heads (31, 3); offsets (31, 3) = rest tails - heads; parents (31,) (parent before child).
    Returns (G (B, 31, 3, 3) world rotations, stack (B, 62, 3) [heads; tails], rot (B, 31, 3, 3) local):
    ``SkeletonFitter.pose`` with Rodrigues (``models.body.rotations.rotvec_to_matrix``) and
    ``models.body.skeleton.global_transforms`` in one compiled loop.
    """
    B = params.shape[0]
    nb = rest_heads.shape[0]
    rot = np.empty((B, nb, 3, 3))
    G = np.empty((B, nb, 3, 3))
    stack = np.empty((B, 2 * nb, 3))
    for b in range(B):
        _local_rotations(params[b], rot[b], free_index)
        _chain(params[b], rot[b], G[b], stack[b], rest_heads, offsets, parents)
    return G, stack, rot

@njit(cache=True, inline="always")
def _mm3(a, b):
    """(3, 3) a @ b written out: numba's ``@`` calls BLAS, whose first use imports scipy.linalg (~0.1 s)."""
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]
    return out


@njit(cache=True, inline="always")
def _rodrigues(x, y, z):
    """``models.body.rotations.rotvec_to_matrix`` of one axis-angle (3, 3)."""
    th = math.sqrt(x * x + y * y + z * z)
    if th < 1e-8:
        a, b = 1.0 - th * th / 6.0, 0.5 - th * th / 24.0
    else:
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / (th * th)
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + a * K + b * _mm3(K, K)


@njit(cache=True)
def _align(u, v):
    """``models.body.rotations.align_rotation``: the smallest rotation taking direction u onto v."""
    a = u / math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
    b = v / math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    axis = np.cross(a, b)
    s = math.sqrt(axis[0] ** 2 + axis[1] ** 2 + axis[2] ** 2)
    c = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, np.array([1.0, 0.0, 0.0]))
        if math.sqrt(perp[0] ** 2 + perp[1] ** 2 + perp[2] ** 2) < 1e-6:
            perp = np.cross(a, np.array([0.0, 1.0, 0.0]))
        perp = math.pi * perp / math.sqrt(perp[0] ** 2 + perp[1] ** 2 + perp[2] ** 2)
        return _rodrigues(perp[0], perp[1], perp[2])
    w = axis / s * math.atan2(s, c)
    return _rodrigues(w[0], w[1], w[2])


@njit(cache=True)
def matrix_rotvec(m):
    """Axis-angle (3,) of a rotation matrix (3, 3): scipy's ``Rotation.from_matrix(m).as_rotvec()``
    (Shepperd's quaternion, then the angle by atan2) for an orthogonal m."""
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    q = np.empty(4)
    choice, best = 3, tr
    for i in range(3):  # argmax over (m00, m11, m22, trace), first maximum
        if m[i, i] > best or (m[i, i] == best and i < choice):
            choice, best = i, m[i, i]
    if choice != 3:
        i = choice
        j = (i + 1) % 3
        k = (j + 1) % 3
        q[i] = 1.0 - tr + 2.0 * m[i, i]
        q[j] = m[j, i] + m[i, j]
        q[k] = m[k, i] + m[i, k]
        q[3] = m[k, j] - m[j, k]
    else:
        q[0] = m[2, 1] - m[1, 2]
        q[1] = m[0, 2] - m[2, 0]
        q[2] = m[1, 0] - m[0, 1]
        q[3] = 1.0 + tr
    q /= math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if q[3] < 0:
        q = -q
    angle = 2.0 * math.atan2(math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2]), q[3])
    if angle <= 1e-3:
        a2 = angle * angle
        scale = 2.0 + a2 / 12.0 + 7.0 * a2 * a2 / 2880.0
    else:
        scale = angle / math.sin(angle / 2.0)
    return scale * q[:3]


@njit(cache=True)
def aim_bones(params, slots, bones, parents_of, child_vecs, targets, rest_heads, offsets, parents, free_index):
    """``SkeletonFitter._aim``: for each aimed free bone in turn (slot k of the parameters, bone index,
    its parent), rotate it so that its child joint (rest offset ``child_vecs[q]`` from its head) points
    at ``targets[q]``, re-posing after each bone. Returns the new (N_PARAMS,) parameters."""
    p = params.copy()
    P = p.reshape(1, -1)
    for q in range(slots.shape[0]):
        G, stack, _ = pose_batch(P, rest_heads, offsets, parents, free_index)
        b = bones[q]
        gp = G[0, parents_of[q]]
        cv = child_vecs[q]
        u = np.empty(3)
        for i in range(3):
            u[i] = gp[i, 0] * cv[0] + gp[i, 1] * cv[1] + gp[i, 2] * cv[2]
        want = targets[q] - stack[0, b]
        if math.sqrt(want[0] * want[0] + want[1] * want[1] + want[2] * want[2]) < 1e-6 \
                or math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2]) < 1e-6:
            continue
        r = matrix_rotvec(_mm3(_mm3(gp.T, _align(u, want)), gp))
        k = slots[q]
        p[6 + 3 * k], p[7 + 3 * k], p[8 + 3 * k] = r[0], r[1], r[2]
    return p
