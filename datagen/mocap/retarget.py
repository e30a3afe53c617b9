"""Map a BVH motion onto the cmu_mb rig: naming scheme, axes, units, frame rate, rest-pose alignment.

Why rest-pose alignment and not "copy the local rotations": our rig rests in MakeHuman's A-pose (arms
~45 degrees down), the CMU files rest in a T-pose, and the Daz-friendly files have other bones
altogether. Copying locals would leave every arm 45 degrees off. Instead, per frame, the source's
global rotations G^s (converted to our axes) drive our bones through a fixed per-bone correction

    G_i = G^s_{s(i)} C_i,    C_i d^rig_i = d^src_i  (minimal rotation, rest directions, unit vectors)

so that our posed bone direction G_i d^rig_i equals the source's posed direction G^s d^src_i exactly.
Our locals are then R_i = G_parent^T G_i (the project convention: local rotations in world-aligned
rest frames, ``models.body.skeleton``). A bone whose source segment has zero length (cmu_mb's Hips and
LeftHand: their children sit at the same point) inherits its parent's correction, which keeps the
rig's own rest relation to the parent; a bone with no source joint gets the identity local.

The pelvis (:data:`RIGID_PELVIS`: Hips, LHipJoint, RHipJoint) is not direction-aligned, for every
scheme: it moves rigidly with the source root. Hips keeps C = I (our rest frame = the source root's) and
L/RHipJoint take the Hips global rotation, so their locals are exactly the identity and a leg's whole
global orientation lives in LeftUpLeg / RightUpLeg (still direction-aligned to the source thigh, so
thigh / shin / foot directions match the source's). Aligning the hip-joint bones instead rotated them by
a constant 38-56 degrees that was skeleton design, not pose: CMU's hip joints sit ~10 cm below and
7.7 cm beside the root, ours 2.4 cm below and 11 cm beside; the Daz thighs hang off ``hip`` via
``lButtock``. That put the posed hip joints 10-13 cm apart instead of the rig's ~21 cm, swung every
vertex skinned to L/RHipJoint (pelvis, buttocks) by ~5 cm in every frame, and made consumers that keep
only the anatomical bones (``models.fit.skeleton_fit.params_from_pose`` drops LHipJoint) see thighs cross.

Axes: a conventional BVH (every CMU file) is Y up and the character faces +Z at rest; ours is Z up,
facing -Y, left +X, so v_ours = M v_bvh with M = [[1,0,0],[0,0,-1],[0,1,0]] ((x, y, z) -> (x, -z, y))
and G_ours = M G M^T. Exporters that write Z up or a character facing +X get their own signed
permutation M, read off the rest skeleton (:func:`detect_axes`: ankles -> head is up, right thigh ->
left thigh is left). Names: :func:`canonical_name` drops case, namespaces (``mixamorig:``) and SMPL's
``m_avg_`` before the scheme tables (CMU's three, Mixamo / LaFAN1, SMPL) are matched.
Units: CMU units (x 0.0254 / 0.45 m) for cmu_mb and ASF names; the Daz files are centimetres. Both
are the candidate that makes the rest skeleton human-sized (:func:`detect_unit`).

Root: the source pelvis trajectory (metres) is scaled by ratio = our rest hip height / the source's
rest hip height (each measured from the Hips head down to the lowest rest joint), so a shorter rig
takes shorter strides. Unless ``keep_trajectory``, x and y are shifted so the first frame's pelvis is
above the world origin. The scaled height alone does not put our feet on the floor (the pelvis shapes
differ: with the rigid pelvis and no grounding the lowest joint is off by -3 to +8.5 cm), so by
default (``ground``) the whole sequence's root z is shifted by one constant, measured on our own posed
skeleton: the 5th percentile over frames of the per-frame lowest posed joint (bone heads and tails:
toes and feet when standing) is put at the rig's rest lowest-joint height above the floor (the rest
skeleton's lowest joint z when it is floor-referenced, as ``models.body.model`` skeletons are: feet on
z = 0; ``floor_clearance`` overrides it). A constant keeps jumps as jumps.

Frames that are not human motion are dropped before grounding (``info`` counts them): cgspeed's
synthetic T-pose frame 0; a *calibration lead*, the leading frames that stand in the source's rest
T-pose (every upper arm, forearm, thigh and shin within :data:`CALIBRATION_MAX_DEG` of its rest direction
relative to the root) and the implausibly fast blend out of it that follows (limb directions turning
faster than :data:`CALIBRATION_BLEND_DEG_S`: the Daz-friendly cgspeed files blend from the T-pose into
the capture over their first 4-5 frames at ~3000 deg/s); and frames whose lowest posed joint lies more
than :data:`BELOW_FLOOR_M` below the sequence's median lowest joint (a root metres below the floor; a
real body cannot get there).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from datagen.mocap.bvh import BvhMotion
from models.body.rotations import align_rotation
from models.body.skeleton import BONE_INDEX, BONES, PARENTS, mirror_name, pose_skeleton
from models.errors import HullforgeError
from models.pose.bvh_export import M_BVH

log = logging.getLogger(__name__)

CMU_UNIT_M = 0.0254 / 0.45                      #: metres per CMU length unit (README)
UNIT_CANDIDATES_M = (CMU_UNIT_M, 0.01, 0.0254, 0.001, 1.0)
# M_BVH (models.pose.bvh_export): ours (Z up, faces -Y) <- conventional BVH (Y up, faces +Z); what
# detect_axes finds on every CMU file. Other files get the signed permutation their rest skeleton shows.
AMC2BVH_DEFAULT_FRAME_TIME = 0.033333           #: amc2bvh's header default; CMU captured at 120 fps
CMU_FPS = 120.0


class RetargetError(HullforgeError):
    """The motion cannot be mapped onto the rig (unknown naming scheme); says which file and why."""


@dataclass
class RigMotion:
    """A motion on the cmu_mb rig, in the project pose convention (``models.body.skeleton``).

    rotations: (F, 31, 3, 3) local rotations in world-aligned rest frames. root_position: (F, 3) metres,
    world frame (Z up, floor z = 0), position of the Hips head. fps: frames per second of these arrays.
    """

    name: str
    source: str
    scheme: str
    fps: float
    rotations: np.ndarray
    root_position: np.ndarray
    synthetic: bool = False
    info: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.rotations.shape[0])


@dataclass(frozen=True)
class RetargetConfig:
    """fps: output rate (None keeps the source rate). drop_tpose: "auto" drops frame 0 when it is
    cgspeed's synthetic T-pose (root rotation exactly zero). keep_trajectory: keep the scaled source
    x, y instead of starting above the origin. fix_amc2bvh_rate: read ASF-named files whose header says
    amc2bvh's default 0.033333 s as the true 120 fps. unit_m: metres per file unit (None: detected from
    the rest skeleton's size). ground (default on): shift the sequence's root z by one constant so the 5th
    percentile over frames of the rig's per-frame lowest posed joint sits at floor_clearance (None: the
    rest skeleton's lowest joint z, i.e. the rest skeleton is floor-referenced, mesh feet on z = 0);
    off keeps the scaled source height (feet up to 8.5 cm off the floor, module doc). drop_calibration:
    drop a leading calibration T-pose and the blend out of it (module doc). below_floor_m: drop frames
    whose lowest joint is this far below the median lowest joint (None: :data:`BELOW_FLOOR_M`; 0 or
    negative: keep every frame)."""

    fps: float | None = 30.0
    drop_tpose: bool | str = "auto"
    keep_trajectory: bool = False
    fix_amc2bvh_rate: bool = True
    unit_m: float | None = None
    ground: bool = True
    floor_clearance: float | None = None
    drop_calibration: bool = True
    below_floor_m: float | None = None


# --- naming schemes --------------------------------------------------------------------------------
# Per scheme: our bone -> (source joint, source tail) where the tail names the joint (or "end" for the
# End Site) whose rest position fixes the source bone direction; None = derived (see _source_tail).

_MB = {b: (b, None) for b in BONES}
_MB_NAMES_2008 = {"LeftHandFinger1": "LFingers", "RightHandFinger1": "RFingers"}
_MB_NAMES_2010 = {"LeftHandFinger1": "LeftHandIndex1", "RightHandFinger1": "RightHandIndex1"}

_ASF_LEFT = {
    "LHipJoint": "lhipjoint", "LeftUpLeg": "lfemur", "LeftLeg": "ltibia", "LeftFoot": "lfoot",
    "LeftToeBase": "ltoes", "LeftShoulder": "lclavicle", "LeftArm": "lhumerus", "LeftForeArm": "lradius",
    "LeftHand": "lwrist", "LeftFingerBase": "lhand", "LeftHandFinger1": "lfingers", "LThumb": "lthumb",
}
_ASF_NAMES = {
    "Hips": "hip", "LowerBack": "lowerback", "Spine": "upperback", "Spine1": "thorax",
    "Neck": "lowerneck", "Neck1": "upperneck", "Head": "head", **_ASF_LEFT,
    **{mirror_name(b): "r" + s[1:] for b, s in _ASF_LEFT.items()},
}

_DAZ = {
    "Hips": ("hip", "abdomen"), "LowerBack": ("hip", "abdomen"), "Spine": ("abdomen", "chest"),
    "Spine1": ("chest", "neck"), "Neck": ("neck", "head"), "Neck1": ("neck", "head"), "Head": ("head", "end"),
}
for _side, _S in (("Left", "l"), ("Right", "r")):
    _L = _side[0]
    _DAZ.update({
        f"{_L}HipJoint": ("hip", f"{_S}Thigh"), f"{_side}UpLeg": (f"{_S}Thigh", f"{_S}Shin"),
        f"{_side}Leg": (f"{_S}Shin", f"{_S}Foot"), f"{_side}Foot": (f"{_S}Foot", "end"),
        f"{_side}Shoulder": (f"{_S}Collar", f"{_S}Shldr"), f"{_side}Arm": (f"{_S}Shldr", f"{_S}ForeArm"),
        f"{_side}ForeArm": (f"{_S}ForeArm", f"{_S}Hand"), f"{_side}Hand": (f"{_S}Hand", f"{_S}Mid1"),
        f"{_side}FingerBase": (f"{_S}Mid1", f"{_S}Mid2"), f"{_side}HandFinger1": (f"{_S}Mid2", "end"),
        f"{_L}Thumb": (f"{_S}Thumb1", f"{_S}Thumb2"),
    })

# Mixamo (and most game rigs exported from it or named like it, e.g. LaFAN1): three spine joints, no
# hip-joint or lower-back bones, Neck -> Head -> HeadTop_End, fingers LeftHandIndex1..., names often
# behind a namespace ("mixamorig:Hips", removed by canonical_name).
_MIXAMO_LEFT = {
    "LeftUpLeg": ("LeftUpLeg", None), "LeftLeg": ("LeftLeg", None), "LeftFoot": ("LeftFoot", None),
    "LeftToeBase": ("LeftToeBase", None), "LeftShoulder": ("LeftShoulder", None), "LeftArm": ("LeftArm", None),
    "LeftForeArm": ("LeftForeArm", None), "LeftHand": ("LeftHand", None),
    "LeftFingerBase": ("LeftHandMiddle1", None), "LeftHandFinger1": ("LeftHandMiddle2", None),
    "LThumb": ("LeftHandThumb1", None),
}
_MIXAMO = {
    "Hips": ("Hips", None), "LowerBack": ("Spine", None), "Spine": ("Spine1", None), "Spine1": ("Spine2", None),
    "Neck": ("Neck", "Head"), "Neck1": ("Neck", "Head"), "Head": ("Head", None), **_MIXAMO_LEFT,
    **{mirror_name(b): (s.replace("Left", "Right"), t) for b, (s, t) in _MIXAMO_LEFT.items()},
}
# SMPL's 24 joints as BVH exporters of AMASS / SMPL fits name them (joint = the head of the bone it
# rotates: L_Hip rotates the thigh, L_Shoulder the upper arm, L_Collar the clavicle).
_SMPL_LEFT = {
    "LeftUpLeg": "L_Hip", "LeftLeg": "L_Knee", "LeftFoot": "L_Ankle", "LeftToeBase": "L_Foot",
    "LeftShoulder": "L_Collar", "LeftArm": "L_Shoulder", "LeftForeArm": "L_Elbow", "LeftHand": "L_Wrist",
    "LeftFingerBase": "L_Hand",
}
_SMPL = {
    "Hips": ("Pelvis", None), "LowerBack": ("Spine1", None), "Spine": ("Spine2", None), "Spine1": ("Spine3", None),
    "Neck": ("Neck", "Head"), "Neck1": ("Neck", "Head"), "Head": ("Head", None),
    **{b: (s, None) for b, s in _SMPL_LEFT.items()},
    **{mirror_name(b): ("R" + s[1:], None) for b, s in _SMPL_LEFT.items()},
}
#: SMPL-X / smplx-package spellings of the same joints (``left_hip``, ...).
_SMPL_LONG = {b: s.replace("L_", "left_").replace("R_", "right_").lower() for b, (s, _) in _SMPL.items()}

#: scheme -> our bone -> (source joint, tail or None). cmu_mb accepts both finger namings. Names are
#: matched by :func:`canonical_name` (case, namespaces and SMPL's ``m_avg_`` prefixes ignored).
SCHEMES: dict[str, dict[str, tuple[str, str | None]]] = {
    "cmu_mb": _MB,
    "cmu_asf": {b: (s, None) for b, s in _ASF_NAMES.items()},
    "daz": _DAZ,
    "mixamo": _MIXAMO,
    "smpl": _SMPL,
}
_ALIASES = {"cmu_mb": (_MB_NAMES_2008, _MB_NAMES_2010), "cmu_asf": ({"Hips": "root"},),
            "mixamo": ({"LeftToeBase": "LeftToe", "RightToeBase": "RightToe"},), "smpl": (_SMPL_LONG,)}
#: What :func:`detect_unit` finds on the CMU files of each scheme (the Daz-friendly ones are in cm).
DEFAULT_UNIT = {"cmu_mb": CMU_UNIT_M, "cmu_asf": CMU_UNIT_M, "daz": 0.01}
#: Prefixes some exporters put before every joint name (SMPL's Unity / FBX rigs: ``m_avg_L_Hip``).
_NAME_PREFIXES = ("m_avg_", "f_avg_")
#: A rest skeleton's up and left directions must lie within this angle of a file axis (module doc).
AXIS_MAX_DEG = 30.0

#: Pelvis bones that move rigidly with the source root instead of being direction-aligned (module doc),
#: for every scheme.
RIGID_PELVIS = ("Hips", "LHipJoint", "RHipJoint")
#: Percentile over frames of the per-frame lowest posed joint that grounding puts at the floor clearance.
GROUND_PERCENTILE = 5.0

#: Limb bones whose source directions decide whether a frame is a calibration T-pose.
CALIBRATION_BONES = ("LeftArm", "LeftForeArm", "RightArm", "RightForeArm",
                     "LeftUpLeg", "LeftLeg", "RightUpLeg", "RightLeg")
#: A frame is a calibration T-pose when every CALIBRATION_BONES direction (relative to the root) is within
#: this angle of its rest (T-pose) direction. Measured: the Daz files' first kept frame 22-30 deg, the
#: nearest real captured start (05_11, arms spread) 47 deg, every other file >= 62 deg.
CALIBRATION_MAX_DEG = 35.0
#: After a calibration pose, frames keep being dropped while some limb direction turns faster than this
#: (deg/s). Measured: the Daz blend 700-4700 deg/s, its first settled frame 80-570 deg/s.
CALIBRATION_BLEND_DEG_S = 600.0
#: The calibration lead is looked for in the first this many seconds only.
CALIBRATION_MAX_S = 1.0
#: Frames whose lowest posed joint is this far (metres) below the sequence's median lowest joint are
#: dropped. Measured over all 79 CMU files: real frames reach at most 0.21 m below it (05_06 ballet;
#: cartwheels 0.16-0.17 m).
BELOW_FLOOR_M = 0.5

#: Our bone -> the child bone whose head is its tail (the chain continues there).
_CHAIN_CHILD = {"Hips": "LowerBack", "Spine1": "Neck", "LeftHand": "LeftFingerBase",
                "RightHand": "RightFingerBase"}


def _chain_child(bone: str) -> str | None:
    if bone in _CHAIN_CHILD:
        return _CHAIN_CHILD[bone]
    kids = [BONES[c] for c in np.flatnonzero(PARENTS == BONE_INDEX[bone])]
    return kids[0] if len(kids) == 1 else None


def canonical_name(name: str) -> str:
    """A joint name as the scheme tables are matched: the part after a namespace (``mixamorig:``,
    ``Armature|``) and SMPL's ``m_avg_`` / ``f_avg_`` prefix, lower case."""
    n = str(name).rsplit(":", 1)[-1].rsplit("|", 1)[-1]
    for prefix in _NAME_PREFIXES:
        if n.lower().startswith(prefix):
            n = n[len(prefix):]
    return n.lower()


def bone_map(scheme: str, joints: list[str]) -> dict[str, tuple[str, str | None]]:
    """Our bone -> (source joint, tail) for the joints present in this file (aliases resolved), with the
    file's own spelling of both names."""
    table = dict(SCHEMES[scheme])
    present: dict[str, str] = {}
    for j in joints:
        present.setdefault(canonical_name(j), j)
    out = {}
    for bone, (src, tail) in table.items():
        cands = [src] + [a[bone] for a in _ALIASES.get(scheme, ()) if bone in a]
        hit = next((present[canonical_name(c)] for c in cands if canonical_name(c) in present), None)
        if hit is not None:
            out[bone] = (hit, tail if tail in (None, "end") else present.get(canonical_name(tail), tail))
    return out


def detect_scheme(joints: list[str], path: str = "<bvh>") -> str:
    """The naming scheme whose table covers the most joint names; refuses when none covers half."""
    best, score = None, 0.0
    for scheme, table in SCHEMES.items():
        frac = len(bone_map(scheme, joints)) / len(table)
        if frac > score:
            best, score = scheme, frac
    if best is None or score < 0.5:
        raise RetargetError(f"{path}: joint names {joints[:6]}... match no known naming scheme "
                            f"(expected one of {', '.join(SCHEMES)})")
    return best


def detect_axes(rest: np.ndarray, idx: dict[str, int], bmap: dict, path: str = "<bvh>") -> np.ndarray:
    """(3, 3) signed permutation M, v_ours = M v_file, from the rest joint positions (J, 3) file units.

    Up is the file axis nearest the direction from the mean of the ankles to the head joint, left the one
    nearest the direction from the right thigh's head to the left one's (else from the right upper arm's
    to the left's); ours is x = left, z = up, y = z x x (the body faces -Y). Both must lie within
    :data:`AXIS_MAX_DEG` of an axis, so a conventional BVH (Y up, facing +Z) gives exactly ``M_BVH``, a
    Z-up or sideways-facing export its own permutation, and a skeleton that is not axis-aligned at rest
    is refused (its facing would be a guess). idx: source joint -> row; bmap: :func:`bone_map`.
    """
    def at(*bones):
        rows = [rest[idx[bmap[b][0]]] for b in bones if b in bmap]
        return np.mean(rows, axis=0) if len(rows) == len(bones) else None

    head, feet = at("Head"), at("LeftFoot", "RightFoot")
    pairs = [(at("LeftUpLeg"), at("RightUpLeg")), (at("LeftArm"), at("RightArm"))]
    left = next((lft - rgt for lft, rgt in pairs if lft is not None and rgt is not None
                 and np.linalg.norm(lft - rgt) > 1e-9), None)
    if head is None or feet is None or left is None or np.linalg.norm(head - feet) < 1e-9:
        raise RetargetError(f"{path}: cannot tell the up and left axes of the rest skeleton (needs the head, "
                            "both ankles and both thighs or upper arms)")
    rows = []
    for what, v in (("left", left), ("up", head - feet)):
        u = v / np.linalg.norm(v)
        k = int(np.argmax(np.abs(u)))
        if np.degrees(np.arccos(min(1.0, abs(u[k])))) > AXIS_MAX_DEG:
            raise RetargetError(f"{path}: the rest skeleton's {what} direction {np.round(u, 3).tolist()} is more "
                                f"than {AXIS_MAX_DEG:g} deg from every file axis; expected an axis-aligned rest pose")
        e = np.zeros(3)
        e[k] = np.sign(u[k])
        rows.append(e)
    x, z = rows
    if abs(x @ z) > 0.5:
        raise RetargetError(f"{path}: the rest skeleton's left and up directions lie along the same file axis")
    return np.stack([x, np.cross(z, x), z])


def detect_unit(rest_positions: np.ndarray, up: int = 1) -> float:
    """Metres per file unit: the candidate that makes the rest joint span closest to 1.45 m.

    rest_positions: (J, 3) file units; up: the file's up axis (1: Y, the BVH convention). Joints only
    span ankle/toe to head joint (~1.35-1.5 m in CMU and Daz files), hence 1.45 m rather than a full
    stature.
    """
    span = float(np.ptp(rest_positions[:, up]))
    return min(UNIT_CANDIDATES_M, key=lambda u: abs(np.log(max(span * u, 1e-9) / 1.45)))


def rest_positions(m: BvhMotion) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """(J, 3) rest joint positions and End Site positions, file units and axes."""
    P = m.forward_kinematics(rest=True)[1][0]
    ends = {j: P[j] + off for j, off in m.end_sites.items()}
    return P, ends


def source_segments(m: BvhMotion, bmap, P, ends) -> dict[str, tuple[str, str, np.ndarray | None]]:
    """Our bone -> (source joint, tail joint or "end", rest direction (3,) file units and axes or None
    when the segment has no length)."""
    idx = {n: i for i, n in enumerate(m.joints)}
    out = {}
    for bone, (src, tail) in bmap.items():
        j = idx[src]
        if tail is None:
            child = _chain_child(bone)
            tail = bmap[child][0] if child in bmap and bmap[child][0] != src else "end"
        if tail == "end":
            end = ends.get(j)
            kids = m.children(j)
            if end is None and len(kids) == 1:
                end = P[kids[0]]
            d = None if end is None else end - P[j]
        else:
            d = P[idx[tail]] - P[j] if tail in idx else None
        out[bone] = (src, tail, d if d is not None and np.linalg.norm(d) > 1e-6 else None)
    return out


def is_tpose_frame(m: BvhMotion) -> bool:
    """cgspeed's synthetic frame 0: root rotation channels exactly zero (real capture never is)."""
    if m.n_frames < 2:
        return False
    cols = [c for n, c in zip(m.channels[0], m.channel_index[0], strict=True) if n.endswith("rotation")]
    return bool(np.all(m.frames[0, cols] == 0.0) and np.any(m.frames[1, cols] != 0.0))


def calibration_lead(Gs: np.ndarray, seg: dict, idx: dict, fps: float, axes: np.ndarray = M_BVH) -> int:
    """How many leading frames are a calibration T-pose or the fast blend out of it (module doc).

    Gs: (F, J, 3, 3) source global rotations in our axes (synthetic frame 0 already removed); seg: our
    bone -> (source joint, tail, rest direction (3,) file axes or None); idx: source joint -> index.
    """
    bones = [b for b in CALIBRATION_BONES if b in seg and seg[b][2] is not None]
    F = Gs.shape[0]
    if not bones or F == 0:
        return 0
    rel = np.swapaxes(Gs[:, :1], -1, -2) @ Gs                     # relative to the root
    dirs, rest = [], []
    for b in bones:
        d = axes @ seg[b][2]
        d = d / np.linalg.norm(d)
        dirs.append(rel[:, idx[seg[b][0]]] @ d)
        rest.append(d)
    dirs = np.stack(dirs, axis=1)                                  # (F, n, 3)
    off_t = np.degrees(np.arccos(np.clip(dirs @ np.stack(rest).T, -1, 1)[:, range(len(bones)), range(len(bones))]))
    tpose = off_t.max(axis=1) < CALIBRATION_MAX_DEG
    turn = np.degrees(np.arccos(np.clip(np.sum(dirs[1:] * dirs[:-1], -1), -1, 1))).max(axis=1) * fps
    n, limit = 0, min(F, int(round(CALIBRATION_MAX_S * fps)))
    while n < limit and (tpose[n] or (n > 0 and turn[n - 1] > CALIBRATION_BLEND_DEG_S)):
        n += 1
    return n if n < F else 0                                       # never the whole file


def below_floor(lowest: np.ndarray, margin: float = BELOW_FLOOR_M) -> np.ndarray:
    """(F,) bool: frames whose lowest joint z (F,) is more than margin below the median lowest joint."""
    if lowest.size == 0 or margin <= 0:
        return np.zeros(lowest.shape, bool)
    return lowest < np.median(lowest) - margin


def source_fps(m: BvhMotion, scheme: str, cfg: RetargetConfig) -> float:
    if cfg.fix_amc2bvh_rate and scheme == "cmu_asf" and abs(m.frame_time - AMC2BVH_DEFAULT_FRAME_TIME) < 1e-5:
        return CMU_FPS
    return 1.0 / m.frame_time


def resample(rotations: np.ndarray, root: np.ndarray, fps_in: float, fps_out: float, reference: bool = False):
    """Resample (F, B, 3, 3) rotations (slerp per bone) and (F, 3) positions (linear) to fps_out.

    reference: one scipy ``Slerp`` per bone (the definition; the fast path equals it bit for bit)."""
    F = rotations.shape[0]
    if F < 2 or abs(fps_in - fps_out) < 1e-9:
        return rotations, root
    t_in = np.arange(F) / fps_in
    n_out = int(np.floor(t_in[-1] * fps_out + 1e-9)) + 1
    t_out = np.arange(n_out) / fps_out
    pos = np.stack([np.interp(t_out, t_in, root[:, k]) for k in range(3)], axis=1)
    if reference or t_out[-1] > t_in[-1]:  # (the latter: let scipy's Slerp raise its range error)
        rot = np.empty((n_out,) + rotations.shape[1:])
        for b in range(rotations.shape[1]):
            rot[:, b] = Slerp(t_in, Rotation.from_matrix(rotations[:, b]))(t_out).as_matrix()
        return rot, pos
    # scipy's Slerp, step for step, over every bone at once (one Rotation of B x n_out instead of B Slerps),
    # on only the source frames each output frame interpolates between (a quarter of them from 120 to
    # 30 fps): the same elementwise operations on the same values, so the same bits (68 -> 32 ms a trial
    # against slerping every source frame, over the 79 CMU trials).
    B = rotations.shape[1]
    ind = np.searchsorted(t_in, t_out) - 1
    ind[t_out == t_in[0]] = 0
    alpha = (t_out - t_in[ind]) / np.diff(t_in)[ind]
    r0 = Rotation.from_matrix(np.swapaxes(rotations[ind], 0, 1).reshape(-1, 3, 3))       # bone-major
    r1 = Rotation.from_matrix(np.swapaxes(rotations[ind + 1], 0, 1).reshape(-1, 3, 3))
    steps = Rotation.from_rotvec((r0.inv() * r1).as_rotvec() * np.tile(alpha, B)[:, None])
    rot = (r0 * steps).as_matrix().reshape(B, n_out, 3, 3)
    return np.ascontiguousarray(np.swapaxes(rot, 0, 1)), pos


def hip_height(heads: np.ndarray, tails: np.ndarray | None = None, root: int = 0) -> float:
    """Height of the root joint above the lowest rest joint, same units as the (N, 3) Z-up inputs."""
    pts = heads if tails is None else np.concatenate([heads, tails])
    return float(heads[root, 2] - pts[:, 2].min())


def rest_lowest_joint(rest_heads, rest_tails) -> float:
    """z of the rest skeleton's lowest bone head or tail (its height above the floor when the rest
    skeleton is floor-referenced, e.g. ``models.body.model``: lowest body vertex at z = 0)."""
    return float(min(np.min(np.asarray(rest_heads)[:, 2]), np.min(np.asarray(rest_tails)[:, 2])))


def lowest_joint_percentile(rest_heads, rest_tails, rotations, root_position,
                            q: float = GROUND_PERCENTILE) -> float:
    """The q-th percentile over frames of the per-frame lowest posed bone head or tail z, metres."""
    heads, tails = pose_skeleton(rest_heads, rest_tails, rotations, root_position)
    lowest = np.minimum(heads[..., 2].min(axis=-1), tails[..., 2].min(axis=-1))
    return float(np.percentile(lowest, q))


def retarget(m: BvhMotion, rest_heads: np.ndarray, rest_tails: np.ndarray,
             config: RetargetConfig | None = None, scheme: str | None = None) -> RigMotion:
    """Retarget one BVH motion onto the rig whose rest skeleton is (31, 3) heads and tails, metres."""
    cfg = config or RetargetConfig()
    scheme = scheme or detect_scheme(m.joints, m.path)
    bmap = bone_map(scheme, m.joints)
    idx = {n: i for i, n in enumerate(m.joints)}
    P, ends = rest_positions(m)
    M = detect_axes(P, idx, bmap, m.path)        # M_BVH for conventional files (every CMU one)
    unit = cfg.unit_m or detect_unit(P, up=int(np.argmax(np.abs(M[2]))))  # CMU units, cm for Daz (tested)
    seg = source_segments(m, bmap, P, ends)

    rigid = RIGID_PELVIS
    d_rig = np.asarray(rest_tails, float) - np.asarray(rest_heads, float)
    C = np.broadcast_to(np.eye(3), (len(BONES), 3, 3)).copy()
    for i, bone in enumerate(BONES):
        d = seg[bone][2] if bone in seg and bone not in rigid else None
        if d is not None and np.linalg.norm(d_rig[i]) > 1e-9:
            C[i] = align_rotation(d_rig[i], M @ d)
        elif PARENTS[i] >= 0:
            C[i] = C[PARENTS[i]]

    drop = is_tpose_frame(m) if cfg.drop_tpose == "auto" else bool(cfg.drop_tpose)
    first = 1 if drop else 0
    fps_in = source_fps(m, scheme, cfg)
    L = m.local_rotations()[first:]
    Gs = np.empty_like(L)
    for j, p in enumerate(m.parents):
        Gs[:, j] = L[:, j] if p < 0 else Gs[:, p] @ L[:, j]
    Gs = M @ Gs @ M.T                                                # (F, J, 3, 3), our axes

    F = Gs.shape[0]
    G = np.empty((F, len(BONES), 3, 3))
    for i, bone in enumerate(BONES):
        if bone in rigid and PARENTS[i] >= 0:
            G[:, i] = G[:, PARENTS[i]]                               # rigid pelvis: identity local
        elif bone in bmap:
            G[:, i] = Gs[:, idx[bmap[bone][0]]] @ C[i]
        else:
            G[:, i] = G[:, PARENTS[i]] if PARENTS[i] >= 0 else np.eye(3)
    R = np.empty_like(G)
    R[:, 0] = G[:, 0]
    R[:, 1:] = np.swapaxes(G[:, PARENTS[1:]], -1, -2) @ G[:, 1:]

    P_m = (P @ M.T) * unit
    ends_m = np.array([e for e in ends.values()]).reshape(-1, 3) @ M.T * unit
    src_h = hip_height(np.concatenate([P_m, ends_m]), None, root=0)
    ratio = hip_height(np.asarray(rest_heads), np.asarray(rest_tails)) / src_h
    root = (m.root_positions()[first:] @ M.T) * unit * ratio

    # drop what is not human motion: a calibration lead, frames far below the floor (module doc)
    keep = np.ones(F, bool)
    n_cal = calibration_lead(Gs, seg, idx, fps_in, M) if cfg.drop_calibration else 0
    keep[:n_cal] = False
    margin = BELOW_FLOOR_M if cfg.below_floor_m is None else float(cfg.below_floor_m)
    if F:
        heads, tails = pose_skeleton(rest_heads, rest_tails, R, root)
        lowest = np.minimum(heads[..., 2].min(axis=-1), tails[..., 2].min(axis=-1))
        sunk = below_floor(lowest, margin)
    else:
        lowest, sunk = np.zeros(0), np.zeros(0, bool)
    keep &= ~sunk
    kept = np.flatnonzero(keep)
    if len(kept) and np.any(np.diff(kept) > 1):
        log.warning("%s: dropped frames inside the motion (below the floor: %d); the sequence jumps there",
                    m.path, int(sunk.sum()))
    R, root = R[kept], root[kept]
    F = len(kept)

    if not cfg.keep_trajectory and F:
        root[:, :2] -= root[0, :2]
    shift = 0.0
    if cfg.ground and F:                    # at the source rate: the shift does not depend on fps
        clearance = rest_lowest_joint(rest_heads, rest_tails) if cfg.floor_clearance is None \
            else float(cfg.floor_clearance)
        # = lowest_joint_percentile(rest_heads, rest_tails, R, root): a joint's z does not depend on the
        # root's x, y, so the kept frames' lowest z above are those numbers, bit for bit
        shift = clearance - float(np.percentile(lowest[kept], GROUND_PERCENTILE))
        root[:, 2] += shift

    fps = cfg.fps or fps_in
    R, root = resample(R, root, fps_in, fps)
    return RigMotion(name=Path(m.path).stem, source=m.path, scheme=scheme, fps=float(fps), rotations=R,
                     root_position=root, synthetic=False,
                     info={"unit_m": unit, "axes": M.astype(int).tolist(), "hip_ratio": ratio,
                           "dropped_tpose": drop, "source_fps": fps_in,
                           "dropped_calibration": int(n_cal), "dropped_below_floor": int(sunk.sum()),
                           "source_frames": kept + first,
                           "ground_shift_m": shift,
                           "segments": {b: v[:2] for b, v in seg.items()
                                        if v[2] is not None and b not in rigid}})
