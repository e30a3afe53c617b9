"""Ground truth per frame: root, orientation convention (extrinsic xyz, yaw = Z angle), joints."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from datagen.frame.ground_truth import ORIENTATION_CONVENTION, ground_truth, orientation_angles
from models.body.skeleton import H36M_NAMES, pose_skeleton


def _rest():
    rng = np.random.default_rng(1)
    heads = rng.normal(scale=0.3, size=(31, 3))
    return heads, heads + rng.normal(scale=0.1, size=(31, 3))


def test_pure_yaw_gives_z_angle_only():
    R = Rotation.from_euler("z", 0.7).as_matrix()
    assert np.allclose(orientation_angles(R), [0, 0, 0.7])


def test_convention_is_extrinsic_xyz():
    a, b, c = 0.2, -0.3, 1.1
    Rx, Ry, Rz = (Rotation.from_euler(k, x).as_matrix() for k, x in zip("xyz", (a, b, c), strict=True))
    R = Rz @ Ry @ Rx  # extrinsic: x first, then y, then z about the fixed world axes
    assert np.allclose(orientation_angles(R), [a, b, c])
    assert "extrinsic xyz" in ORIENTATION_CONVENTION


def test_ground_truth_fields():
    heads, tails = _rest()
    rng = np.random.default_rng(2)
    rot = Rotation.random(31, random_state=3).as_matrix()
    root = np.array([0.5, -0.2, 0.9])
    gt = ground_truth(heads, tails, rot, root, rng.normal(size=10))
    h, t = pose_skeleton(heads, tails, rot, root)
    assert np.allclose(gt.root, root) and np.allclose(gt.heads, h) and np.allclose(gt.tails, t)
    assert gt.joints.shape == (len(H36M_NAMES), 3) == (17, 3)
    assert np.allclose(gt.joints[0], root)                       # pelvis = Hips head
    assert np.allclose(gt.joints[10], t[16])                     # head = Head tail
    assert gt.yaw == pytest.approx(Rotation.from_matrix(rot[0]).as_euler("xyz")[2])
    assert gt.shape.shape == (10,)
