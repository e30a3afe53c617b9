"""Motions from other rigs: Mixamo / LaFAN1-style and SMPL naming, namespaces, units, Z-up and sideways axes.

No such file is vendored (Mixamo's are not redistributable, AMASS's need a licence), so each variant is
made from a real CMU capture (``tests/data``): the same motion written on another skeleton — another
hierarchy (joints the other rig lacks removed, their rotations folded into the kept joints' globals),
other names, other units, the whole world turned — as those exporters lay it out. Every limb and spine
joint keeps its global rotation and rest direction, so the retargeted limbs must be those of the
original to text precision, whatever the names, units and axes.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from datagen.mocap import retarget as rt
from datagen.mocap.bvh import BvhMotion, load_bvh
from models.body.skeleton import BONE_INDEX
from models.pose.bvh_export import euler_zxy_degrees
from tests import shared_paths

SOURCE = shared_paths.VENDORED / "mocap" / "cmu" / "mb_verbatim" / "35_17.bvh"
#: Bones mapped to the same source joint in every scheme below (so equal to text precision).
COMPARED = ("LeftUpLeg", "LeftLeg", "LeftFoot", "RightUpLeg", "RightLeg", "RightFoot", "LowerBack", "Spine",
            "Spine1", "LeftShoulder", "LeftArm", "LeftForeArm", "RightShoulder", "RightArm", "RightForeArm")

_SIDES = (("Left", "L_", "left_"), ("Right", "R_", "right_"))
MIXAMO = {"Hips": "Hips", "LowerBack": "Spine", "Spine": "Spine1", "Spine1": "Spine2", "Neck": "Neck",
          "Head": "Head"}
SMPL = {"Hips": "Pelvis", "LowerBack": "Spine1", "Spine": "Spine2", "Spine1": "Spine3", "Neck": "Neck",
        "Head": "Head"}
for side, short, _ in _SIDES:
    for b in ("UpLeg", "Leg", "Foot", "ToeBase", "Shoulder", "Arm", "ForeArm", "Hand"):
        MIXAMO[side + b] = side + b
    for b, s in (("UpLeg", "Hip"), ("Leg", "Knee"), ("Foot", "Ankle"), ("ToeBase", "Foot"), ("Shoulder", "Collar"),
                 ("Arm", "Shoulder"), ("ForeArm", "Elbow"), ("Hand", "Wrist"), ("FingerBase", "Hand")):
        SMPL[side + b] = short + s
SMPL_LONG = {k: v.replace("L_", "left_").replace("R_", "right_").lower() for k, v in SMPL.items()}


def variant_text(m: BvhMotion, rename: dict, A=None, scale: float = 1.0, prefix: str = "") -> str:
    """BVH text of m's motion on the joints named in ``rename`` (renamed ``prefix + rename[j]``), lengths
    times ``scale``, the whole world turned by the rotation A (file axes of the variant = A @ m's)."""
    A = np.eye(3) if A is None else A
    G, P = m.forward_kinematics()
    rest = m.forward_kinematics(rest=True)[1][0]
    keep = [j for j, n in enumerate(m.joints) if n in rename]
    kept = set(keep)

    def parent(j):
        p = int(m.parents[j])
        while p >= 0 and p not in kept:
            p = int(m.parents[p])
        return p

    par = {j: parent(j) for j in keep}
    kids = {j: [c for c in keep if par[c] == j] for j in keep}
    lines = ["HIERARCHY"]

    def vec(v):
        return " ".join(f"{x + 0.0:.9f}" for x in v)

    def emit(j, depth):
        ind = "  " * depth
        off = rest[j] if par[j] < 0 else rest[j] - rest[par[j]]
        lines.append(f"{ind}{'ROOT' if par[j] < 0 else 'JOINT'} {prefix}{rename[m.joints[j]]}")
        lines.append(ind + "{")
        lines.append(f"{ind}  OFFSET {vec(A @ off * scale)}")
        lines.append(f"{ind}  CHANNELS " + ("6 Xposition Yposition Zposition " if par[j] < 0 else "3 ")
                     + "Zrotation Xrotation Yrotation")
        for c in kids[j]:
            emit(c, depth + 1)
        if not kids[j]:
            below = [c for c in range(len(m.joints)) if m.parents[c] == j]
            end = m.end_sites.get(j, rest[below[0]] - rest[j] if below else np.zeros(3))
            lines.extend([f"{ind}  End Site", ind + "  {", f"{ind}    OFFSET {vec(A @ end * scale)}", ind + "  }"])
        lines.append(ind + "}")

    emit(keep[0], 0)
    order = []

    def walk(j):
        order.append(j)
        for c in kids[j]:
            walk(c)

    walk(keep[0])
    Gp = np.stack([G[:, par[j]] if par[j] >= 0 else np.broadcast_to(np.eye(3), G[:, j].shape) for j in order], 1)
    local = A @ (np.swapaxes(Gp, -1, -2) @ G[:, order]) @ A.T
    cols = np.concatenate([P[:, keep[0]] @ A.T * scale, euler_zxy_degrees(local).reshape(len(G), -1)], axis=1)
    lines += ["MOTION", f"Frames: {len(G)}", f"Frame Time: {m.frame_time:.12g}"]
    lines += [" ".join(f"{x + 0.0:.9f}" for x in row) for row in cols]
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def source():
    return load_bvh(SOURCE, max_frames=150)


@pytest.fixture(scope="module")
def original(source, base_skeleton):
    return rt.retarget(source, *base_skeleton, rt.RetargetConfig(fps=None))


def _globals(r: rt.RigMotion):
    from models.body.skeleton import PARENTS

    G = np.empty_like(r.rotations)
    for i, p in enumerate(PARENTS):
        G[:, i] = r.rotations[:, i] if p < 0 else G[:, p] @ r.rotations[:, i]
    return G


def _load(tmp_path, text, name="variant.bvh"):
    path = tmp_path / name
    path.write_text(text)
    return load_bvh(path)


VARIANTS = {
    # name: (rename, A (the variant's axes), scale, prefix, scheme)
    "mixamo": (MIXAMO, np.eye(3), 1.0, "mixamorig:", "mixamo"),
    "lafan_cm": ({**MIXAMO, "LeftToeBase": "LeftToe", "RightToeBase": "RightToe"}, np.eye(3), rt.CMU_UNIT_M * 100,
                 "", "mixamo"),
    "smpl_metres_zup": (SMPL, Rotation.from_euler("x", 90, degrees=True).as_matrix(), rt.CMU_UNIT_M, "m_avg_", "smpl"),
    "smplx_names_facing_x": (SMPL_LONG, Rotation.from_euler("y", 90, degrees=True).as_matrix(), rt.CMU_UNIT_M, "",
                             "smpl"),
    "cmu_zup": ({n: n for n in load_bvh(SOURCE, max_frames=1).joints}, Rotation.from_euler("x", 90, degrees=True)
                .as_matrix(), 1.0, "", "cmu_mb"),
}


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_other_rigs_retarget_like_the_original(name, source, original, base_skeleton, tmp_path):
    rename, A, scale, prefix, scheme = VARIANTS[name]
    m = _load(tmp_path, variant_text(source, rename, A, scale, prefix))
    assert rt.detect_scheme(m.joints, m.path) == scheme
    r = rt.retarget(m, *base_skeleton, rt.RetargetConfig(fps=None))
    assert r.scheme == scheme
    # the axes found are the original's turned by A; the unit is the one the variant was written in
    assert np.array_equal(np.array(r.info["axes"]), np.rint(rt.M_BVH @ A.T))
    assert r.info["unit_m"] == pytest.approx(rt.CMU_UNIT_M / scale)
    assert r.n_frames == original.n_frames and r.info["dropped_tpose"] == original.info["dropped_tpose"]
    b = [BONE_INDEX[x] for x in COMPARED]
    assert np.abs(_globals(r)[:, b] - _globals(original)[:, b]).max() < 1e-6
    assert np.abs(r.root_position - original.root_position).max() < 1e-6   # metres


def test_canonical_names():
    assert rt.canonical_name("mixamorig:LeftUpLeg") == "leftupleg"
    assert rt.canonical_name("Armature|mixamorig1:Hips") == "hips"
    assert rt.canonical_name("m_avg_L_Hip") == rt.canonical_name("l_hip") == "l_hip"
    assert rt.canonical_name("lThigh") == "lthigh"


def test_tilted_rest_skeleton_refused(source, base_skeleton, tmp_path):
    A = Rotation.from_euler("x", 45, degrees=True).as_matrix()
    m = _load(tmp_path, variant_text(source, MIXAMO, A), "tilted.bvh")
    with pytest.raises(rt.RetargetError, match=r"tilted\.bvh: the rest skeleton's up direction .* 30 deg"):
        rt.retarget(m, *base_skeleton)


def test_every_cmu_scheme_keeps_the_conventional_axes():
    """The three CMU naming schemes (vendored files) are conventional BVH: their motions stay bit-identical."""
    for path in sorted((SOURCE.parent.parent).glob("*/*.bvh")):
        m = load_bvh(path, max_frames=2)
        bmap = rt.bone_map(rt.detect_scheme(m.joints, str(path)), m.joints)
        idx = {n: i for i, n in enumerate(m.joints)}
        assert np.array_equal(rt.detect_axes(rt.rest_positions(m)[0], idx, bmap, str(path)), rt.M_BVH), path


def test_a_folder_of_other_rigs_is_a_motion_source(source, base_skeleton, tmp_path):
    """What `datasets build` reads: the Mixamo file becomes a motion, the tilted one an error naming it."""
    from datagen.mocap.motions import motion_source

    (tmp_path / "jump_mixamo.bvh").write_text(variant_text(source, MIXAMO, prefix="mixamorig:"))
    (tmp_path / "tilted.bvh").write_text(variant_text(source, SMPL, Rotation.from_euler("z", 50, degrees=True)
                                                      .as_matrix()))
    motions, errors = motion_source(str(tmp_path), 30.0, *base_skeleton)
    assert [(m.name, m.scheme) for m in motions] == [("jump_mixamo", "mixamo")]
    assert motions[0].n_frames == pytest.approx(150 * 30 / 120, abs=2)
    assert len(errors) == 1 and "tilted.bvh" in str(errors[0]) and "left direction" in str(errors[0])
