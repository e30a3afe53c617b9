"""The rotation maths written out in numpy agrees with scipy's, which the pose path does not import."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from models.body.rotations import euler_xyz_to_matrix, matrix_to_euler_xyz, matrix_to_rotvec, rotvec_to_matrix


def test_euler_xyz_is_scipys_to_the_bit():
    rng = np.random.default_rng(0)
    for a in rng.uniform(-np.pi, np.pi, (500, 3)):
        assert np.array_equal(euler_xyz_to_matrix(a), Rotation.from_euler("xyz", a).as_matrix()), a


def test_matrix_to_rotvec_is_scipys_near_zero_near_pi_and_in_between():
    rng = np.random.default_rng(1)
    axes = rng.normal(size=(600, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, np.pi, 200), rng.uniform(0, 1e-3, 200), np.pi - rng.uniform(0, 1e-6, 200)])
    R = np.concatenate([Rotation.from_rotvec(axes * angles[:, None]).as_matrix(), np.eye(3)[None],
                        Rotation.from_rotvec(np.pi * np.eye(3)).as_matrix()])
    got = matrix_to_rotvec(R)
    assert np.abs(got - Rotation.from_matrix(R).as_rotvec()).max() < 1e-14
    assert np.abs(rotvec_to_matrix(got) - R).max() < 1e-12
    assert matrix_to_rotvec(R[:6].reshape(2, 3, 3, 3)).shape == (2, 3, 3)


def test_matrix_to_euler_xyz_inverts_euler_xyz_and_is_scipys():
    rng = np.random.default_rng(2)
    for a in rng.uniform(-np.pi, np.pi, (500, 3)) * np.array([1.0, 0.5, 1.0]):
        R = euler_xyz_to_matrix(a)
        got = matrix_to_euler_xyz(R)
        assert np.abs(euler_xyz_to_matrix(got) - R).max() < 1e-14
        assert np.abs(got - Rotation.from_matrix(R).as_euler("xyz")).max() < 1e-9
    for b in (np.pi / 2, -np.pi / 2):                 # gimbal lock: the matrix still comes back
        R = euler_xyz_to_matrix([0.3, b, 0.1])
        assert np.abs(euler_xyz_to_matrix(matrix_to_euler_xyz(R)) - R).max() < 1e-14
