"""The rotation math the project shares: yaw about world +Z, axis-angle <-> matrix, and "align a to b".

One home so data generation, training and the runtime use the same conventions (world Z up; a yaw turns
body -> world). Rodrigues is written out rather than calling scipy per call because the skeleton fit
evaluates it batched on every residual call, where ``Rotation`` object creation dominates.
"""

from __future__ import annotations

import numpy as np


def yaw_matrix(yaw: float) -> np.ndarray:
    """(3, 3) rotation by ``yaw`` radians about world +Z (body -> world)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotvec_to_matrix(r: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle (radians) -> (..., 3, 3) rotations (Rodrigues; exact near 0)."""
    r = np.asarray(r, dtype=np.float64)
    th = np.linalg.norm(r, axis=-1)[..., None, None]
    K = np.zeros(r.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -r[..., 2], r[..., 1], -r[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = r[..., 2], -r[..., 1], r[..., 0]
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    return np.eye(3) + a * K + b * (K @ K)


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 3) axis-angle, robust near pi: scipy's ``Rotation.from_matrix(R)
    .as_rotvec()`` algorithm (Shepperd's quaternion from the largest of the diagonal and the trace, then
    the angle by atan2), within 1e-15; its compiled one-matrix twin is ``matrix_rotvec`` of the kinematics kernels.
    Written out because importing ``scipy.spatial`` costs a one-frame pose call ~0.2 s CPU."""
    m = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    choice = np.argmax(np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2], tr], axis=1), axis=1)
    q = np.empty((len(m), 4))
    for i in range(3):
        s = choice == i
        j, k = (i + 1) % 3, (i + 2) % 3
        q[s, i] = 1.0 - tr[s] + 2.0 * m[s, i, i]
        q[s, j] = m[s, j, i] + m[s, i, j]
        q[s, k] = m[s, k, i] + m[s, i, k]
        q[s, 3] = m[s, k, j] - m[s, j, k]
    s = choice == 3
    q[s, 0] = m[s, 2, 1] - m[s, 1, 2]
    q[s, 1] = m[s, 0, 2] - m[s, 2, 0]
    q[s, 2] = m[s, 1, 0] - m[s, 0, 1]
    q[s, 3] = 1.0 + tr[s]
    q /= np.sqrt((q * q).sum(axis=1))[:, None]
    q[q[:, 3] < 0] *= -1.0
    angle = 2.0 * np.arctan2(np.sqrt((q[:, :3] * q[:, :3]).sum(axis=1)), q[:, 3])
    small = angle <= 1e-3
    a2 = angle * angle
    scale = np.where(small, 2.0 + a2 / 12.0 + 7.0 * a2 * a2 / 2880.0,
                     angle / np.where(small, 1.0, np.sin(angle / 2.0)))
    return (scale[:, None] * q[:, :3]).reshape(np.shape(R)[:-2] + (3,))


def euler_xyz_to_matrix(angles) -> np.ndarray:
    """(3,) extrinsic xyz Euler radians -> (3, 3) rotation: scipy's ``Rotation.from_euler("xyz", angles)
    .as_matrix()`` to the bit (the same quaternion products, then the same matrix of the quaternion),
    without importing ``scipy.spatial``."""
    a = np.asarray(angles, dtype=np.float64)
    q = None
    for axis in range(3):
        e = np.zeros(4)
        e[axis], e[3] = np.sin(a[axis] / 2.0), np.cos(a[axis] / 2.0)
        if q is None:
            q = e
            continue
        x1, y1, z1, w1 = e                  # extrinsic: the new elementary rotation applies after q
        x2, y2, z2, w2 = q
        q = np.array([w1 * x2 + w2 * x1 + (y1 * z2 - z1 * y2), w1 * y2 + w2 * y1 + (z1 * x2 - x1 * z2),
                      w1 * z2 + w2 * z1 + (x1 * y2 - y1 * x2), w1 * w2 - (x1 * x2 + y1 * y2 + z1 * z2)])
    x, y, z, w = q
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    return np.array([[x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw)],
                     [2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw)],
                     [2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2]])


def matrix_to_euler_xyz(R) -> np.ndarray:
    """(3, 3) rotation -> (3,) extrinsic xyz Euler radians, the inverse of :func:`euler_xyz_to_matrix`
    (``R = Rz(c) Ry(b) Rx(a)``; b in [-pi/2, pi/2], a and c in (-pi, pi]; at b = +-pi/2 only a - c or a + c
    is defined, and a is taken as 0)."""
    m = np.asarray(R, dtype=np.float64)
    b = float(np.arctan2(-m[2, 0], np.hypot(m[0, 0], m[1, 0])))
    if abs(m[2, 0]) > 1.0 - 1e-12:                       # gimbal lock: the yaw carries the whole turn
        return np.array([0.0, b, float(np.arctan2(-m[0, 1], m[1, 1]))])
    return np.array([float(np.arctan2(m[2, 1], m[2, 2])), b, float(np.arctan2(m[1, 0], m[0, 0]))])


def align_rotation(a, b) -> np.ndarray:
    """(3, 3) smallest rotation taking direction a onto direction b (both (3,), any length > 0);
    for opposite directions, a half turn about an axis normal to a."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0, 0])
        if np.linalg.norm(perp) < 1e-6:
            perp = np.cross(a, [0, 1.0, 0])
        return rotvec_to_matrix(np.pi * perp / np.linalg.norm(perp))
    return rotvec_to_matrix(axis / s * np.arctan2(s, c))
