"""Whole-motion transforms on the rig: left/right mirror, global yaw about the start, start offset.

Why here and not in the renderer: they widen a motion library (every built-in motion faces -Y, every
capture has one handedness) without new data, and they are exact in the pose convention
(``models.body.skeleton``: local rotations in world-aligned rest frames). A global rotation Q of the body
changes only the root's local (R_0 -> Q R_0; every other local is relative to its parent's global and
cancels). A reflection S = diag(-1, 1, 1) through the x = 0 plane maps bone i's local onto its mirror
bone as S R S (a proper rotation again), and the root path as x -> -x; posed on a left/right
symmetric rest skeleton the mirrored motion's joints are exactly the reflected joints of the original
(on the real rig, up to its small asymmetry).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from datagen.mocap.retarget import RigMotion
from models.body.rotations import yaw_matrix
from models.body.skeleton import BONE_INDEX, BONES, mirror_name

#: Reflection through the x = 0 plane (the body's left/right: left is +X).
MIRROR = np.diag([-1.0, 1.0, 1.0])
#: Bone index -> its mirror bone's index (itself for the spine and head).
MIRROR_INDEX = np.array([BONE_INDEX[mirror_name(b)] for b in BONES])


def mirror_motion(m: RigMotion) -> RigMotion:
    """The left/right mirror image of a motion: bones swapped with their mirrors, rotations reflected
    through x = 0, root path x -> -x. Mirroring twice gives the original back exactly."""
    R = np.asarray(m.rotations, dtype=np.float64)[:, MIRROR_INDEX]
    R = MIRROR @ R @ MIRROR
    root = np.asarray(m.root_position, dtype=np.float64) * np.array([-1.0, 1.0, 1.0])
    info = dict(m.info, mirrored=not m.info.get("mirrored", False))
    name = m.name[: -len("_mirror")] if m.name.endswith("_mirror") else m.name + "_mirror"
    return replace(m, name=name, rotations=R, root_position=root, info=info)


def place_motion(m: RigMotion, yaw=0.0, offset=(0.0, 0.0, 0.0)) -> RigMotion:
    """Turn the whole motion by ``yaw`` radians about world +Z through the first frame's root position
    (a scalar, or (F,) per frame for a slow drift), then move it by ``offset`` (x, y) or (x, y, z) metres.

    The first frame's root stays where it was plus the offset; the body faces yaw from -Y
    (``models.body.rotations.yaw_matrix``, counter-clockwise seen from above).
    """
    R = np.asarray(m.rotations, dtype=np.float64).copy()
    root = np.asarray(m.root_position, dtype=np.float64)
    F = R.shape[0]
    if np.ndim(yaw) not in (0, 1) or (np.ndim(yaw) == 1 and len(yaw) != F):
        raise ValueError(f"{m.name}: yaw: expected a scalar or ({F},) radians, got shape {np.shape(yaw)}")
    yaw_f = np.broadcast_to(np.asarray(yaw, dtype=np.float64), (F,))
    off = np.zeros(3)
    o = np.asarray(offset, dtype=np.float64).ravel()
    if o.size not in (2, 3):
        raise ValueError(f"{m.name}: offset: expected (x, y) or (x, y, z) metres, got {o.size} values")
    off[: o.size] = o
    Q = np.stack([yaw_matrix(a) for a in yaw_f]) if F else np.zeros((0, 3, 3))
    pivot = root[0] * np.array([1.0, 1.0, 0.0]) if F else np.zeros(3)
    R[:, 0] = Q @ R[:, 0]
    new_root = pivot + np.einsum("fij,fj->fi", Q, root - pivot) + off
    info = dict(m.info, yaw=float(yaw_f[0]) if np.ndim(yaw) == 0 and F else np.asarray(yaw_f).tolist(),
                offset=off.tolist())
    return replace(m, rotations=R, root_position=new_root, info=info)
