"""Shotton et al.'s 31 body parts: the names, what each part locates, and the vertex-labelling rule.

Labels are given once, in the rest pose, from the skeleton:
1. every vertex belongs to the region of its dominant skin-weight bone (head, neck, torso, upper/lower
   arm, hand, upper/lower leg, foot);
2. a vertex of a limb within ``JOINT_RADIUS`` x (adjacent bone length) of a joint centre, and weighted
   to one of the joint's two bones, takes the joint part (nearest joint wins);
3. head and torso are split into quadrants: left/right at the body's midline x, upper/lower at the
   head bone's midpoint / halfway between pelvis and thorax.
The rule is applied to the left half (x >= 0) and mirrored onto the right through the mesh's vertex
mirror map, so left and right parts mirror each other exactly even where MakeHuman's skin weights are
not quite symmetric. Voxels later take the part of their nearest posed vertex.
"""

from __future__ import annotations

import numpy as np

from models.body.skeleton import BONE_INDEX, mirror_name

PARTS: tuple[str, ...] = (
    "LU_Head", "RU_Head", "LW_Head", "RW_Head", "Neck", "L_Shoulder", "R_Shoulder",
    "LU_Arm", "RU_Arm", "LW_Arm", "RW_Arm", "L_Elbow", "R_Elbow", "L_Wrist", "R_Wrist",
    "L_Hand", "R_Hand", "LU_Torso", "RU_Torso", "LW_Torso", "RW_Torso",
    "LU_Leg", "RU_Leg", "LW_Leg", "RW_Leg", "L_Knee", "R_Knee", "L_Ankle", "R_Ankle", "L_Foot", "R_Foot",
)
PART_INDEX: dict[str, int] = {p: i for i, p in enumerate(PARTS)}
N_PARTS = len(PARTS)
#: (31,) index of each part's mirror image.
MIRROR: np.ndarray = np.array([PART_INDEX[mirror_name(p)] for p in PARTS], dtype=np.int64)

#: Each part -> (kind, joints it locates). A joint is (bone, "head" | "tail"); a joint part locates
#: its one joint, a segment part the midpoint of its two (the paper's eq. 3).
_H = "head"
_T = "tail"
PART_TABLE: dict[str, tuple[str, tuple[tuple[str, str], ...]]] = {
    "Neck": ("joint", (("Neck1", _H),)),
    "L_Shoulder": ("joint", (("LeftArm", _H),)), "R_Shoulder": ("joint", (("RightArm", _H),)),
    "L_Elbow": ("joint", (("LeftForeArm", _H),)), "R_Elbow": ("joint", (("RightForeArm", _H),)),
    "L_Wrist": ("joint", (("LeftHand", _H),)), "R_Wrist": ("joint", (("RightHand", _H),)),
    "L_Knee": ("joint", (("LeftLeg", _H),)), "R_Knee": ("joint", (("RightLeg", _H),)),
    "L_Ankle": ("joint", (("LeftFoot", _H),)), "R_Ankle": ("joint", (("RightFoot", _H),)),
    "LU_Head": ("segment", (("Head", _H), ("Head", _T))), "RU_Head": ("segment", (("Head", _H), ("Head", _T))),
    "LW_Head": ("segment", (("Neck1", _H), ("Head", _H))), "RW_Head": ("segment", (("Neck1", _H), ("Head", _H))),
    "LU_Arm": ("segment", (("LeftArm", _H), ("LeftForeArm", _H))),
    "RU_Arm": ("segment", (("RightArm", _H), ("RightForeArm", _H))),
    "LW_Arm": ("segment", (("LeftForeArm", _H), ("LeftHand", _H))),
    "RW_Arm": ("segment", (("RightForeArm", _H), ("RightHand", _H))),
    "L_Hand": ("segment", (("LeftHand", _H), ("LeftHand", _T))),
    "R_Hand": ("segment", (("RightHand", _H), ("RightHand", _T))),
    "LU_Torso": ("segment", (("Neck", _H), ("LeftArm", _H))),
    "RU_Torso": ("segment", (("Neck", _H), ("RightArm", _H))),
    "LW_Torso": ("segment", (("Spine", _H), ("LeftUpLeg", _H))),
    "RW_Torso": ("segment", (("Spine", _H), ("RightUpLeg", _H))),
    "LU_Leg": ("segment", (("LeftUpLeg", _H), ("LeftLeg", _H))),
    "RU_Leg": ("segment", (("RightUpLeg", _H), ("RightLeg", _H))),
    "LW_Leg": ("segment", (("LeftLeg", _H), ("LeftFoot", _H))),
    "RW_Leg": ("segment", (("RightLeg", _H), ("RightFoot", _H))),
    "L_Foot": ("segment", (("LeftFoot", _H), ("LeftToeBase", _H))),
    "R_Foot": ("segment", (("RightFoot", _H), ("RightToeBase", _H))),
}
JOINT_PARTS: tuple[int, ...] = tuple(PART_INDEX[p] for p in PARTS if PART_TABLE[p][0] == "joint")
SEGMENT_PARTS: tuple[int, ...] = tuple(PART_INDEX[p] for p in PARTS if PART_TABLE[p][0] == "segment")

#: Joint part -> (bone whose head is the centre, bones a vertex must be weighted to, the bone whose rest
#: length scales the radius, fraction). Radii make each joint part a band about as wide as Shotton's
#: figure shows: a quarter to a third of the limb segment.
JOINT_RADIUS: dict[str, tuple[str, tuple[str, ...], str, float]] = {
    "Neck": ("Neck1", ("Neck", "Neck1", "Head", "Spine1"), "Spine1", 0.45),
    "L_Shoulder": ("LeftArm", ("LeftShoulder", "LeftArm"), "LeftArm", 0.3),
    "L_Elbow": ("LeftForeArm", ("LeftArm", "LeftForeArm"), "LeftArm", 0.3),
    "L_Wrist": ("LeftHand", ("LeftForeArm", "LeftHand"), "LeftForeArm", 0.25),
    "L_Knee": ("LeftLeg", ("LeftUpLeg", "LeftLeg"), "LeftUpLeg", 0.22),
    "L_Ankle": ("LeftFoot", ("LeftLeg", "LeftFoot"), "LeftLeg", 0.2),
}
#: Where the head splits into upper and lower: this fraction up the head bone (about the eyes).
HEAD_SPLIT = 0.4

_REGION_OF_BONE: dict[str, str] = {
    "Head": "head", "Neck": "neck", "Neck1": "neck",
    "Hips": "torso", "LowerBack": "torso", "Spine": "torso", "Spine1": "torso",
    "LHipJoint": "torso", "RHipJoint": "torso", "LeftShoulder": "torso", "RightShoulder": "torso",
    "LeftArm": "L_UArm", "LeftForeArm": "L_WArm", "LeftHand": "L_Hand", "LeftFingerBase": "L_Hand",
    "LeftHandFinger1": "L_Hand", "LThumb": "L_Hand",
    "LeftUpLeg": "L_ULeg", "LeftLeg": "L_WLeg", "LeftFoot": "L_Foot", "LeftToeBase": "L_Foot",
    "RightArm": "R_UArm", "RightForeArm": "R_WArm", "RightHand": "R_Hand", "RightFingerBase": "R_Hand",
    "RightHandFinger1": "R_Hand", "RThumb": "R_Hand",
    "RightUpLeg": "R_ULeg", "RightLeg": "R_WLeg", "RightFoot": "R_Foot", "RightToeBase": "R_Foot",
}
_LIMB_PART = {"L_UArm": "LU_Arm", "L_WArm": "LW_Arm", "L_Hand": "L_Hand", "L_ULeg": "LU_Leg",
              "L_WLeg": "LW_Leg", "L_Foot": "L_Foot"}


def joint_position(heads: np.ndarray, tails: np.ndarray, ref: tuple[str, str]) -> np.ndarray:
    arr = heads if ref[1] == "head" else tails
    return arr[..., BONE_INDEX[ref[0]], :]


def part_targets(heads: np.ndarray, tails: np.ndarray) -> np.ndarray:
    """(..., 31, 3) what each part locates: its joint, or the midpoint of its two joints."""
    out = []
    for p in PARTS:
        refs = PART_TABLE[p][1]
        out.append(np.mean([joint_position(heads, tails, r) for r in refs], axis=0))
    return np.stack(out, axis=-2)


def _left_labels(v, heads, tails, dominant) -> np.ndarray:
    """Rule 1-3 for every vertex as if it were on the left (x >= 0) side."""
    names = [b for b in BONE_INDEX]
    region = np.array([_REGION_OF_BONE[names[b]] for b in dominant])
    lab = np.full(len(v), -1, dtype=np.int64)
    # Segment parts of the limbs (left bones only; right-dominant vertices on the left side are rare
    # slivers at the midline and take the left counterpart).
    for reg, part in _LIMB_PART.items():
        lab[(region == reg) | (region == "R" + reg[1:])] = PART_INDEX[part]
    lab[region == "neck"] = PART_INDEX["Neck"]
    hz = heads[BONE_INDEX["Head"], 2] + HEAD_SPLIT * (tails[BONE_INDEX["Head"], 2] - heads[BONE_INDEX["Head"], 2])
    head = region == "head"
    lab[head & (v[:, 2] >= hz)] = PART_INDEX["LU_Head"]
    lab[head & (v[:, 2] < hz)] = PART_INDEX["LW_Head"]
    tz = 0.5 * (heads[BONE_INDEX["Hips"], 2] + heads[BONE_INDEX["Neck"], 2])
    torso = region == "torso"
    lab[torso & (v[:, 2] >= tz)] = PART_INDEX["LU_Torso"]
    lab[torso & (v[:, 2] < tz)] = PART_INDEX["LW_Torso"]
    # Joint parts override, nearest joint first.
    best = np.full(len(v), np.inf)
    for part, (jbone, adjacent_bones, scale_bone, frac) in JOINT_RADIUS.items():
        c = heads[BONE_INDEX[jbone]]
        r = frac * float(np.linalg.norm(tails[BONE_INDEX[scale_bone]] - heads[BONE_INDEX[scale_bone]]))
        d = np.linalg.norm(v - c, axis=1)
        names = set(adjacent_bones) | {mirror_name(b) for b in adjacent_bones}
        adjacent = np.isin(dominant, [BONE_INDEX[b] for b in names])
        take = adjacent & (d < r) & (d < best)
        lab[take] = PART_INDEX[part]
        best[take] = d[take]
    return lab


def label_vertices(vertices, heads, tails, weights_idx, weights_val, mirror=None) -> np.ndarray:
    """(V,) part index per rest-pose vertex.

    vertices (V, 3), heads/tails (31, 3) metres, rest pose; weights_idx/val (V, k) skin weights
    (column 0 = largest); mirror (V,) the mirror vertex of each vertex. Without ``mirror`` the right
    side is labelled by reflecting the vertex and skeleton through x = 0 (same rule, no map).
    """
    v = np.asarray(vertices, dtype=np.float64)
    heads = np.asarray(heads, dtype=np.float64)
    tails = np.asarray(tails, dtype=np.float64)
    order = np.argmax(np.take_along_axis(weights_val, np.argsort(-weights_val, axis=1), 1), axis=1)
    dominant = weights_idx[np.arange(len(v)), np.argsort(-weights_val, axis=1)[np.arange(len(v)), order]]
    lab = _left_labels(v, heads, tails, dominant)
    right = v[:, 0] < 0
    if mirror is not None:
        src = np.asarray(mirror)[right]
        lab[right] = MIRROR[lab[src]]
    else:
        flip = np.array([1.0, 1, 1])
        flip[0] = -1
        mirrored_bones = np.array([BONE_INDEX[mirror_name(b)] for b in BONE_INDEX])
        vh = heads[mirrored_bones] * flip
        vt = tails[mirrored_bones] * flip
        lab_r = _left_labels(v[right] * flip, vh, vt, mirrored_bones[dominant[right]])
        lab[right] = MIRROR[lab_r]
    if np.any(lab < 0):
        raise AssertionError(f"{int(np.sum(lab < 0))} vertices left unlabelled")
    return lab


def palette() -> np.ndarray:
    """(31, 3) uint8 distinct colours, left/right parts in related hues; fixed, for every picture."""
    import colorsys

    cols = []
    for i in range(N_PARTS):
        h = (i * 0.618033988749895) % 1.0
        s = 0.55 + 0.45 * ((i * 7) % 3) / 2
        val = 0.65 + 0.35 * ((i * 5) % 2)
        cols.append([int(255 * c) for c in colorsys.hsv_to_rgb(h, s, val)])
    return np.array(cols, dtype=np.uint8)
