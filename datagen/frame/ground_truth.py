"""Per-frame ground truth from a pose: root, orientation angles, the 17 evaluation joints, all bones.

Orientation convention (stored in every shard): the root (Hips) rotation — in the project convention
(``models.body.skeleton``) the root's local rotation is its world rotation — as extrinsic xyz Euler angles
(scipy ``'xyz'``), radians, world frame Z up. R = Rz(yaw) Ry(b) Rx(a), so the Z angle is applied last
and is the heading about the vertical: ``yaw`` = angles[2], the angle the shape context's human frame
rotates by.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from models.body.skeleton import h36m_from_bones, pose_skeleton

ORIENTATION_CONVENTION = ("root rotation as extrinsic xyz Euler angles (scipy 'xyz'), radians, "
                          "world frame Z up; yaw = angle about Z")


@dataclass(frozen=True)
class GroundTruth:
    """root (3,) metres (Hips head); orientation (3,) radians; joints (17, 3) metres, H3.6M order;
    heads, tails (31, 3) metres, all rig bones; shape (K,) body PCA coefficients."""

    root: np.ndarray
    orientation: np.ndarray
    joints: np.ndarray
    heads: np.ndarray
    tails: np.ndarray
    shape: np.ndarray

    @property
    def yaw(self) -> float:
        return float(self.orientation[2])


def orientation_angles(root_rotation) -> np.ndarray:
    """(3, 3) root rotation -> (3,) extrinsic xyz Euler angles, radians."""
    return Rotation.from_matrix(np.asarray(root_rotation, dtype=np.float64)).as_euler("xyz")


def ground_truth(rest_heads, rest_tails, rotations, root_position, shape) -> GroundTruth:
    """rest_heads/rest_tails (31, 3) metres (the subject's rest skeleton); rotations (31, 3, 3) local,
    project convention; root_position (3,) metres; shape (K,) coefficients."""
    heads, tails = pose_skeleton(rest_heads, rest_tails, rotations, root_position)
    return GroundTruth(root=heads[0].copy(), orientation=orientation_angles(np.asarray(rotations)[0]),
                       joints=h36m_from_bones(heads, tails), heads=heads, tails=tails,
                       shape=np.asarray(shape, dtype=np.float64).copy())
