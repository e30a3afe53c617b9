"""The cmu_mb skeleton (31 bones, named as in CMU MotionBuilder BVH files) and its forward kinematics.

Pose convention (project-wide): each bone's local rotation is expressed in a *world-aligned rest frame*
at the bone's head — in the rest pose every bone frame has the world's axes (Z up, metres; the body
faces -Y and its left is +X). This is the BVH convention (joints carry offsets, not orientations),
so BVH rotations apply after a fixed rest-pose alignment, and it is the SMPL convention, so the
linear-blend-skinning below is the textbook one. Blender's bone rolls are a Blender detail and are
converted in ``datagen.blender.scene`` only.

The numpy LBS here is the reference that Blender's skinning is tested against.
"""

from __future__ import annotations

import numpy as np

#: Bones in a topological order (parent before child). Index 0 is the root (Hips).
BONES: tuple[str, ...] = (
    "Hips", "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase",
    "RHipJoint", "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase",
    "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftFingerBase", "LeftHandFinger1", "LThumb",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand", "RightFingerBase", "RightHandFinger1",
    "RThumb",
)
PARENT_NAMES: dict[str, str | None] = {
    "Hips": None, "LHipJoint": "Hips", "LeftUpLeg": "LHipJoint", "LeftLeg": "LeftUpLeg",
    "LeftFoot": "LeftLeg", "LeftToeBase": "LeftFoot",
    "RHipJoint": "Hips", "RightUpLeg": "RHipJoint", "RightLeg": "RightUpLeg",
    "RightFoot": "RightLeg", "RightToeBase": "RightFoot",
    "LowerBack": "Hips", "Spine": "LowerBack", "Spine1": "Spine", "Neck": "Spine1", "Neck1": "Neck",
    "Head": "Neck1",
    "LeftShoulder": "Spine1", "LeftArm": "LeftShoulder", "LeftForeArm": "LeftArm", "LeftHand": "LeftForeArm",
    "LeftFingerBase": "LeftHand", "LeftHandFinger1": "LeftFingerBase", "LThumb": "LeftHand",
    "RightShoulder": "Spine1", "RightArm": "RightShoulder", "RightForeArm": "RightArm",
    "RightHand": "RightForeArm", "RightFingerBase": "RightHand", "RightHandFinger1": "RightFingerBase",
    "RThumb": "RightHand",
}
BONE_INDEX: dict[str, int] = {b: i for i, b in enumerate(BONES)}
#: (31,) int, parent index per bone, -1 for the root.
PARENTS: np.ndarray = np.array(
    [-1 if PARENT_NAMES[b] is None else BONE_INDEX[PARENT_NAMES[b]] for b in BONES], dtype=np.int64
)

#: The 17 evaluation joints in Human3.6M order: (name, bone, "head" | "tail").
H36M_JOINTS: tuple[tuple[str, str, str], ...] = (
    ("pelvis", "Hips", "head"),
    ("right_hip", "RightUpLeg", "head"), ("right_knee", "RightLeg", "head"),
    ("right_ankle", "RightFoot", "head"),
    ("left_hip", "LeftUpLeg", "head"), ("left_knee", "LeftLeg", "head"), ("left_ankle", "LeftFoot", "head"),
    ("spine", "Spine", "head"), ("thorax", "Neck", "head"), ("neck", "Neck1", "head"),
    ("head", "Head", "tail"),
    ("left_shoulder", "LeftArm", "head"), ("left_elbow", "LeftForeArm", "head"),
    ("left_wrist", "LeftHand", "head"),
    ("right_shoulder", "RightArm", "head"), ("right_elbow", "RightForeArm", "head"),
    ("right_wrist", "RightHand", "head"),
)
H36M_NAMES: tuple[str, ...] = tuple(j[0] for j in H36M_JOINTS)


def mirror_name(name: str) -> str:
    """Left <-> right for bone and part names (``LeftArm``, ``LHipJoint``, ``LU_Arm``, ``L_Knee``)."""
    for a, b in (("Left", "Right"), ("Right", "Left")):
        if name.startswith(a):
            return b + name[len(a):]
    if name[:1] in "LR" and len(name) > 1 and (name[1].isupper() or name[1] in "U_W"):
        return {"L": "R", "R": "L"}[name[0]] + name[1:]
    return name


def h36m_from_bones(heads: np.ndarray, tails: np.ndarray) -> np.ndarray:
    """(..., 31, 3) bone heads and tails -> (..., 17, 3) evaluation joints (same units)."""
    cols = [(heads if end == "head" else tails)[..., BONE_INDEX[bone], :] for _, bone, end in H36M_JOINTS]
    return np.stack(cols, axis=-2)


def global_transforms(rest_heads: np.ndarray, rotations: np.ndarray, root_position: np.ndarray):
    """Per-bone world rotations and posed head positions.

    rest_heads: (31, 3) metres, rest pose. rotations: (F, 31, 3, 3) or (31, 3, 3) local rotations in the
    world-aligned rest frames. root_position: (F, 3) or (3,) world position of the Hips head.
    Returns (G (..., 31, 3, 3), heads (..., 31, 3)).
    """
    rot = np.asarray(rotations, dtype=np.float64)
    single = rot.ndim == 3
    if single:
        rot = rot[None]
    root = np.asarray(root_position, dtype=np.float64).reshape(-1, 3)
    n = rot.shape[0]
    if root.shape[0] != n:
        root = np.broadcast_to(root, (n, 3))
    G = np.empty_like(rot)
    heads = np.empty((n, len(BONES), 3))
    G[:, 0] = rot[:, 0]
    heads[:, 0] = root
    for i in range(1, len(BONES)):
        p = PARENTS[i]
        G[:, i] = G[:, p] @ rot[:, i]
        heads[:, i] = heads[:, p] + G[:, p] @ (rest_heads[i] - rest_heads[p])
    if single:
        return G[0], heads[0]
    return G, heads


def pose_skeleton(rest_heads, rest_tails, rotations, root_position):
    """Posed bone heads and tails, (..., 31, 3) each, metres."""
    G, heads = global_transforms(rest_heads, rotations, root_position)
    tails = heads + np.einsum("...ij,...j->...i", G, np.asarray(rest_tails) - np.asarray(rest_heads))
    return heads, tails


def skin(rest_vertices, rest_heads, weights_idx, weights_val, rotations, root_position):
    """Linear-blend skinning: posed vertices (F, V, 3) or (V, 3), metres.

    rest_vertices (V, 3); weights_idx (V, k) bone indices and weights_val (V, k) normalised weights
    (top-k per vertex); rotations / root_position as in :func:`global_transforms`.
    v' = sum_i w_i (G_i (v - j_i) + j'_i).
    """
    G, heads = global_transforms(rest_heads, rotations, root_position)
    single = G.ndim == 3
    if single:
        G, heads = G[None], heads[None]
    v = np.asarray(rest_vertices, dtype=np.float64)
    out = np.zeros((G.shape[0], v.shape[0], 3))
    for k in range(weights_idx.shape[1]):
        b = weights_idx[:, k]
        w = weights_val[:, k][None, :, None]
        local = v - rest_heads[b]                                # (V, 3)
        moved = np.einsum("fvij,vj->fvi", G[:, b], local) + heads[:, b]
        out += w * moved
    return out[0] if single else out
