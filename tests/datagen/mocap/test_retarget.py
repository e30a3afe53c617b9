"""Retargeting real CMU files of each naming scheme onto the cmu_mb rig (base-mesh rest skeleton)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from datagen.mocap import retarget as rt
from datagen.mocap.bvh import BvhMotion, load_bvh
from models.body import skeleton as sk
from models.body.rotations import align_rotation
from tests.shared_paths import SHARED, requires_shared

CMU = SHARED / "mocap" / "cmu"
needs_cmu = requires_shared("mocap/cmu")
FOLDER_SCHEME = {"mb_verbatim": "cmu_mb", "mb_modified": "cmu_mb", "mb_converted_from_amc": "cmu_mb",
                 "daz_verbatim": "daz", "amc2bvh_raw_verbatim": "cmu_asf"}
ONE_FILE = {"cmu_mb": "mb_verbatim/01_01.bvh", "cmu_mb_2010": "mb_converted_from_amc/02_02.bvh",
            "cmu_mb_modified": "mb_modified/02_01.bvh", "daz": "daz_verbatim/05_01.bvh",
            "cmu_asf": "amc2bvh_raw_verbatim/16_01.bvh"}


@pytest.fixture(scope="module")
def rest(base_skeleton):
    return base_skeleton


def bone_direction_errors(m: BvhMotion, r: rt.RigMotion, heads, tails) -> dict[str, float]:
    """Max angle (degrees) over frames between our posed bone and the source's posed segment, for
    bones whose source tail is a direct child or an End Site (positions from the source's own FK)."""
    G, P = m.forward_kinematics()
    kept = r.info["source_frames"]
    G, P = G[kept], P[kept]
    idx = {n: i for i, n in enumerate(m.joints)}
    out = {}
    for bone, (src, tail) in r.info["segments"].items():
        j = idx[src]
        if tail == "end":
            if j not in m.end_sites:
                continue
            d = np.einsum("fij,j->fi", G[:, j], m.end_sites[j])
        elif m.parents[idx[tail]] == j:
            d = P[:, idx[tail]] - P[:, j]
        else:
            continue
        d = d @ rt.M_BVH.T
        b = sk.BONE_INDEX[bone]
        o = tails[:, b] - heads[:, b]
        cos = np.sum(d * o, 1) / np.linalg.norm(d, axis=1) / np.linalg.norm(o, axis=1)
        out[bone] = float(np.degrees(np.arccos(np.clip(cos, -1, 1))).max())
    return out


@needs_cmu
@pytest.mark.parametrize("folder", sorted(FOLDER_SCHEME))
def test_scheme_detection_per_folder(folder):
    for p in sorted((CMU / folder).glob("*.bvh")):
        m = load_bvh(p, max_frames=2)
        assert rt.detect_scheme(m.joints, str(p)) == FOLDER_SCHEME[folder], p


def test_unknown_scheme_refused():
    with pytest.raises(rt.RetargetError, match="foo.bvh: joint names"):
        rt.detect_scheme(["a", "b", "c"], "foo.bvh")


@needs_cmu
@pytest.mark.parametrize("key", sorted(ONE_FILE))
def test_real_file_follows_source(key, rest):
    H, T = rest
    path = CMU / ONE_FILE[key]
    m = load_bvh(path, max_frames=None if key == "cmu_mb_modified" else 360)
    expected_unit = rt.DEFAULT_UNIT[rt.detect_scheme(m.joints)]
    assert rt.detect_unit(rt.rest_positions(m)[0]) == pytest.approx(expected_unit)
    r = rt.retarget(m, H, T, rt.RetargetConfig(fps=None))
    assert r.rotations.shape == (r.n_frames, 31, 3, 3) and r.root_position.shape == (r.n_frames, 3)
    heads, tails = sk.pose_skeleton(H, T, r.rotations, r.root_position)
    errs = bone_direction_errors(m, r, heads, tails)
    assert len(errs) >= 18, errs                 # legs, spine, arms at least
    assert max(errs.values()) < 3.0, errs
    pelvis = heads[:, 0, 2]
    assert 0.75 < np.median(pelvis) < 1.15
    lowest = np.concatenate([heads, tails], 1)[..., 2].min(axis=1)     # (F,) lowest joint per frame
    assert lowest.min() < 0.06 and lowest.min() > -0.08, (lowest.min(), lowest.max())
    assert np.median(tails[:, sk.BONE_INDEX["Head"], 2] - pelvis) > 0.5        # upright
    np.testing.assert_allclose(heads[0, 0, :2], 0.0, atol=1e-9)               # starts above the origin
    if key == "cmu_mb_modified":                                              # 02_01 walk
        assert np.linalg.norm(heads[-1, 0, :2] - heads[0, 0, :2]) > 1.0


@needs_cmu
def test_tpose_frame_faces_minus_y_with_arms_out(rest):
    """cgspeed's frame 0 is a T-pose facing +Z in BVH: on our rig toes point -Y and arms along +-X."""
    H, T = rest
    m = load_bvh(CMU / "mb_verbatim" / "01_01.bvh", max_frames=3)
    assert rt.is_tpose_frame(m)
    r = rt.retarget(m, H, T, rt.RetargetConfig(fps=None, drop_tpose=False, drop_calibration=False))
    heads, tails = sk.pose_skeleton(H, T, r.rotations[0], r.root_position[0])
    B = sk.BONE_INDEX
    foot = tails[B["LeftFoot"]] - heads[B["LeftFoot"]]
    assert foot[1] < -0.8 * np.linalg.norm(foot[:2]) and foot[1] < 0      # toes forward = -Y
    arm = tails[B["LeftArm"]] - heads[B["LeftArm"]]
    assert np.degrees(np.arccos(arm[0] / np.linalg.norm(arm))) < 20         # left arm out along +X
    assert heads[B["LeftUpLeg"], 0] > heads[B["RightUpLeg"], 0]              # left is +X
    assert not rt.is_tpose_frame(load_bvh(CMU / "mb_modified" / "02_01.bvh", max_frames=3))


@needs_cmu
def test_resample_and_amc2bvh_rate(rest):
    H, T = rest
    m = load_bvh(CMU / "amc2bvh_raw_verbatim" / "16_01.bvh", max_frames=121)
    r = rt.retarget(m, H, T, rt.RetargetConfig(fps=30.0))
    assert r.info["source_fps"] == 120.0 and r.fps == 30.0 and r.n_frames == 31
    full = rt.retarget(m, H, T, rt.RetargetConfig(fps=None))
    np.testing.assert_allclose(r.rotations[::2], full.rotations[::8], atol=1e-9)
    np.testing.assert_allclose(r.root_position, full.root_position[::4], atol=1e-9)
    kept = rt.retarget(m, H, T, rt.RetargetConfig(fps=None, keep_trajectory=True))
    np.testing.assert_allclose(kept.root_position[:, 2], full.root_position[:, 2])
    assert not np.allclose(kept.root_position[0, :2], 0)


@needs_cmu
def test_resample_fast_path_is_scipys_slerp_bit_for_bit(rest):
    """The fast path slerps only the source frames each output frame needs, all bones at once."""
    H, T = rest
    r = rt.retarget(load_bvh(CMU / "mb_verbatim" / "01_01.bvh", max_frames=400), H, T, rt.RetargetConfig(fps=None))
    for fps_out in (30.0, 24.0, 50.0):
        fast = rt.resample(r.rotations, r.root_position, r.fps, fps_out)
        ref = rt.resample(r.rotations, r.root_position, r.fps, fps_out, reference=True)
        assert fast[0].shape == ref[0].shape and fast[0].shape[0] > 50
        assert np.array_equal(fast[0], ref[0]) and np.array_equal(fast[1], ref[1])


def test_resample_slerps_midpoints():
    R = Rotation.from_euler("z", [[0.0], [90.0]], degrees=True).as_matrix().reshape(2, 1, 3, 3)
    root = np.array([[0.0, 0, 0], [1.0, 2, 3]])
    rot, pos = rt.resample(R, root, fps_in=1.0, fps_out=2.0)
    assert rot.shape == (3, 1, 3, 3)
    np.testing.assert_allclose(rot[1, 0], Rotation.from_euler("z", 45, degrees=True).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(pos[1], [0.5, 1, 1.5])


def test_align_rotation():
    rng = np.random.default_rng(1)
    for _ in range(20):
        a, b = rng.normal(size=3), rng.normal(size=3)
        C = align_rotation(a, b)
        np.testing.assert_allclose(C @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-12)
        np.testing.assert_allclose(C @ C.T, np.eye(3), atol=1e-12)
    C = align_rotation(np.array([1.0, 0, 0]), np.array([-1.0, 0, 0]))
    np.testing.assert_allclose(C @ [1, 0, 0], [-1, 0, 0], atol=1e-12)


@needs_cmu
def test_ground_option_puts_feet_on_floor(rest):
    """Grounding (the default) puts the 5th percentile of the lowest posed joint at the rest skeleton's
    lowest-joint height (floor-referenced rest) or at floor_clearance; ground=False keeps the scaled
    source height, and the two differ by one constant shift (jumps stay jumps)."""
    H, T = rest
    m = load_bvh(CMU / "daz_verbatim" / "08_01.bvh", max_frames=200)
    r = rt.retarget(m, H, T, rt.RetargetConfig(fps=None))
    assert rt.lowest_joint_percentile(H, T, r.rotations, r.root_position) == pytest.approx(
        rt.rest_lowest_joint(H, T), abs=1e-9)
    r0 = rt.retarget(m, H, T, rt.RetargetConfig(fps=None, floor_clearance=0.0))
    heads, tails = sk.pose_skeleton(H, T, r0.rotations, r0.root_position)
    lowest = np.concatenate([heads, tails], 1)[..., 2].min(axis=1)
    assert np.percentile(lowest, 5) == pytest.approx(0.0, abs=1e-9)
    off = rt.retarget(m, H, T, rt.RetargetConfig(fps=None, ground=False))
    assert off.info["ground_shift_m"] == 0.0
    np.testing.assert_allclose(r.root_position[:, 2] - off.root_position[:, 2], r.info["ground_shift_m"])
    np.testing.assert_allclose(r.root_position[:, :2], off.root_position[:, :2])


def _segment_distance(p1, q1, p2, q2, n=41):
    """(F,) minimum distance between segments p1q1 and p2q2 ((F, 3) each), sampled at n points."""
    s = np.linspace(0.0, 1.0, n)[None, :, None]
    a, b = p1[:, None] + s * (q1 - p1)[:, None], p2[:, None] + s * (q2 - p2)[:, None]
    return np.linalg.norm(a[:, :, None] - b[:, None], axis=-1).min(axis=(1, 2))


DAZ_FILES = sorted((CMU / "daz_verbatim").glob("*.bvh")) if (CMU / "daz_verbatim").is_dir() else []


@needs_cmu
@pytest.mark.skipif(not DAZ_FILES, reason=f"no Daz-friendly BVH files in {CMU / 'daz_verbatim'}")
@pytest.mark.parametrize("path", DAZ_FILES, ids=lambda p: p.stem)
def test_daz_thighs_do_not_cross_and_legs_follow_source(path, rest):
    """Regression: Daz thighs hang off the root; aligning Hips / LHipJoint gave the hip joints ~38 degree
    locals, and a consumer keeping only the anatomical bones (skeleton_fit drops LHipJoint) saw the
    thighs cross in 88 % of frames. The pelvis is now rigid: hip-joint locals are identity."""
    H, T = rest
    B = sk.BONE_INDEX
    m = load_bvh(path, max_frames=600)
    r = rt.retarget(m, H, T, rt.RetargetConfig(fps=None))
    for b in ("LHipJoint", "RHipJoint"):
        np.testing.assert_allclose(r.rotations[:, B[b]], np.broadcast_to(np.eye(3), (r.n_frames, 3, 3)),
                                   atol=1e-9)
    free_only = r.rotations.copy()
    free_only[:, [B["LHipJoint"], B["RHipJoint"]]] = np.eye(3)            # what skeleton_fit keeps
    for R in (r.rotations, free_only):
        h, _ = sk.pose_skeleton(H, T, R, r.root_position)
        d = _segment_distance(h[:, B["LeftUpLeg"]], h[:, B["LeftLeg"]], h[:, B["RightUpLeg"]],
                              h[:, B["RightLeg"]])
        assert d.min() > 0.08, (path.stem, d.min(), np.mean(d < 0.02))
    # Knees / ankles relative to the hip joint follow the source's (scaled) up to bone lengths, exactly.
    # The retarget copies directions, not lengths, and every Daz-friendly file carries the same fixed Daz
    # skeleton (thigh 36.8 cm, shin 45.4 cm for all subjects; scaled by hip_ratio 1.05: 0.387 / 0.478 m)
    # while the rig has thigh 0.421 / shin 0.382 m. The knee offset is then the constant |dl_thigh| and
    # the ankle offset |dl_thigh u_thigh + dl_shin u_shin|, which grows with knee flexion (the two length
    # differences have opposite signs) up to |dl_thigh| + |dl_shin| = 0.130 m at full flexion. Measured:
    # that prediction equals the error to 1e-15 m in every frame of all 12 files; the former fixed 0.12 m
    # tolerance only failed for the deepest knee bends (09_11 run: 129 deg, 0.1203 m; 85_02 jump twist:
    # 135 deg, 0.1223 m). So the tolerance was wrong, not the retargeting: the test now predicts the
    # offset from the source's own directions and allows 5 mm (~0.7 deg of direction error per bone).
    h, _ = sk.pose_skeleton(H, T, r.rotations, r.root_position)
    P = m.forward_kinematics()[1][r.info["source_frames"]] @ rt.M_BVH.T * r.info["unit_m"] * r.info["hip_ratio"]
    j = {n: i for i, n in enumerate(m.joints)}

    def unit(v):
        n = np.linalg.norm(v, axis=-1, keepdims=True)
        return v / n, n[..., 0]

    for s, side in (("l", "Left"), ("r", "Right")):
        hip_o, hip_s = h[:, B[f"{side}UpLeg"]], P[:, j[f"{s}Thigh"]]
        u_thigh, l_thigh = unit(P[:, j[f"{s}Shin"]] - hip_s)
        u_shin, l_shin = unit(P[:, j[f"{s}Foot"]] - P[:, j[f"{s}Shin"]])
        d_thigh = np.linalg.norm(H[B[f"{side}Leg"]] - H[B[f"{side}UpLeg"]]) - l_thigh       # (F,)
        d_shin = np.linalg.norm(H[B[f"{side}Foot"]] - H[B[f"{side}Leg"]]) - l_shin
        expect = {f"{side}Leg": np.abs(d_thigh),
                  f"{side}Foot": np.linalg.norm(d_thigh[:, None] * u_thigh + d_shin[:, None] * u_shin, axis=1)}
        for ours, src in ((f"{side}Leg", f"{s}Shin"), (f"{side}Foot", f"{s}Foot")):
            err = np.linalg.norm((h[:, B[ours]] - hip_o) - (P[:, j[src]] - hip_s), axis=1)
            assert np.abs(err - expect[ours]).max() < 0.005, (path.stem, ours, np.abs(err - expect[ours]).max())
            assert err.max() <= np.abs(d_thigh).max() + np.abs(d_shin).max() + 0.005, (path.stem, ours)


#: One file per naming scheme, with the source joints whose rest offsets fix thigh / shin / foot.
PELVIS_FILES = {"cmu_mb": "mb_modified/02_01.bvh", "cmu_mb_2010": "mb_converted_from_amc/02_02.bvh",
                "cmu_asf": "amc2bvh_raw_verbatim/16_01.bvh", "daz": "daz_verbatim/05_01.bvh"}


def _source_direction(m: BvhMotion, G, P, src: str, tail: str):
    """(F, 3) posed source segment src -> tail (a joint, or "end": End Site / only child), our axes."""
    idx = {n: i for i, n in enumerate(m.joints)}
    j = idx[src]
    if tail != "end":
        d = P[:, idx[tail]] - P[:, j]
    elif j in m.end_sites:
        d = np.einsum("fij,j->fi", G[:, j], m.end_sites[j])
    else:
        (k,) = m.children(j)
        d = P[:, k] - P[:, j]
    return d @ rt.M_BVH.T


@needs_cmu
@pytest.mark.parametrize("key", sorted(PELVIS_FILES))
def test_pelvis_rigid_legs_follow_source_feet_on_floor(key, rest):
    """Regression (every scheme): the pelvis carries no design-only rotation. Direction-aligning the CMU
    hip-joint bones gave them constant 38-56 degree locals: posed hip joints 10-13 cm apart instead of
    the rig's ~21 cm and every vertex skinned to L/RHipJoint swung by ~5 cm. Now hip-joint locals are
    the identity, the hip separation is the rest rig's, the thighs carry the full leg orientation (leg
    directions = the source's), and grounding puts the lowest joint's 5th percentile at rest height."""
    H, T = rest
    B = sk.BONE_INDEX
    path = CMU / PELVIS_FILES[key]
    m = load_bvh(path, max_frames=480)
    r = rt.retarget(m, H, T, rt.RetargetConfig(fps=None))
    eye = np.broadcast_to(np.eye(3), (r.n_frames, 3, 3))
    for b in ("LHipJoint", "RHipJoint"):                     # identity relative to Hips
        np.testing.assert_allclose(r.rotations[:, B[b]], eye, atol=1e-9, err_msg=f"{key} {b}")
    heads, tails = sk.pose_skeleton(H, T, r.rotations, r.root_position)
    sep = np.linalg.norm(heads[:, B["LeftUpLeg"]] - heads[:, B["RightUpLeg"]], axis=1)
    rest_sep = np.linalg.norm(H[B["LeftUpLeg"]] - H[B["RightUpLeg"]])
    assert np.abs(sep - rest_sep).max() < 1e-3, (key, sep.min(), sep.max(), rest_sep)

    G, P = m.forward_kinematics()
    G, P = G[r.info["source_frames"]], P[r.info["source_frames"]]
    seg = rt.source_segments(m, rt.bone_map(r.scheme, m.joints), *rt.rest_positions(m))
    for side in ("Left", "Right"):
        for bone in (f"{side}UpLeg", f"{side}Leg", f"{side}Foot"):
            src, tail, _ = seg[bone]
            d = _source_direction(m, G, P, src, tail)
            o = tails[:, B[bone]] - heads[:, B[bone]]
            cos = np.sum(d * o, 1) / np.linalg.norm(d, axis=1) / np.linalg.norm(o, axis=1)
            err = np.degrees(np.arccos(np.clip(cos, -1, 1))).max()
            assert err < 3.0, (key, bone, err)

    lowest = np.concatenate([heads, tails], 1)[..., 2].min(axis=1)
    assert abs(np.percentile(lowest, 5) - rt.rest_lowest_joint(H, T)) < 0.01, (key, np.percentile(lowest, 5))
    r30 = rt.retarget(m, H, T)                                 # default 30 fps output: grounded too
    assert abs(rt.lowest_joint_percentile(H, T, r30.rotations, r30.root_position)
               - rt.rest_lowest_joint(H, T)) < 0.01


def _limb_offsets_from_rest(m: BvhMotion, frames) -> np.ndarray:
    """(len(frames),) largest angle (degrees) of an upper arm / forearm / thigh / shin from its rest
    (T-pose) direction, relative to the root, from the source's own forward kinematics."""
    seg = rt.source_segments(m, rt.bone_map(rt.detect_scheme(m.joints), m.joints), *rt.rest_positions(m))
    G = m.forward_kinematics()[0][frames]
    idx = {n: i for i, n in enumerate(m.joints)}
    out = []
    for b in rt.CALIBRATION_BONES:
        src, _, d = seg[b]
        d = d / np.linalg.norm(d)
        v = np.einsum("fji,fjk,k->fi", G[:, 0], G[:, idx[src]], d)
        out.append(np.degrees(np.arccos(np.clip(v @ d, -1, 1))))
    return np.max(out, axis=0)


@needs_cmu
def test_calibration_lead_dropped_on_daz_file(rest):
    """The Daz-friendly cgspeed files blend from their synthetic T-pose into the capture over source frames
    1-5 (limbs turning at ~3000 deg/s, frame 1 within 23 deg of the T-pose): those 5 frames are dropped,
    in all 12 files (the survey in the module doc); no mb file loses a frame."""
    H, T = rest
    m = load_bvh(CMU / "daz_verbatim" / "05_01.bvh", max_frames=240)
    r = rt.retarget(m, H, T, rt.RetargetConfig(fps=None))
    assert r.info["dropped_tpose"] and r.info["dropped_calibration"] == 5
    np.testing.assert_array_equal(r.info["source_frames"], np.arange(6, 240))
    assert _limb_offsets_from_rest(m, [1])[0] < rt.CALIBRATION_MAX_DEG           # near the T-pose
    assert _limb_offsets_from_rest(m, [6])[0] > 60                                # the capture proper
    full = rt.retarget(m, H, T, rt.RetargetConfig(fps=None, drop_calibration=False))
    assert full.n_frames == r.n_frames + 5 and full.info["dropped_calibration"] == 0
    np.testing.assert_allclose(full.rotations[5:], r.rotations, atol=1e-12)
    # the kept motion starts settled: the limb directions turn slowly from the first kept frame on
    heads, tails = sk.pose_skeleton(H, T, r.rotations[:3], r.root_position[:3])
    d = tails[:, sk.BONE_INDEX["LeftArm"]] - heads[:, sk.BONE_INDEX["LeftArm"]]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    assert np.degrees(np.arccos(np.clip(np.sum(d[1:] * d[:-1], 1), -1, 1))).max() * r.fps < 600
    for f in ("mb_verbatim/05_11.bvh", "mb_verbatim/05_08.bvh"):             # arms-spread dance starts
        mm = load_bvh(CMU / f, max_frames=240)
        assert rt.retarget(mm, H, T, rt.RetargetConfig(fps=None)).info["dropped_calibration"] == 0, f


@needs_cmu
def test_frames_far_below_the_floor_dropped(rest):
    """A root metres below the floor in the first frames (as some cgspeed files have; none of the 79
    here does, so a real walk gets 8 such frames): they are dropped, the rest is unchanged."""
    H, T = rest
    m = load_bvh(CMU / "mb_modified" / "02_01.bvh", max_frames=200)
    ref = rt.retarget(m, H, T, rt.RetargetConfig(fps=None, keep_trajectory=True))
    assert ref.info["dropped_below_floor"] == 0 and ref.n_frames == 200
    ty = m.channel_index[0][list(m.channels[0]).index("Yposition")]
    m.frames[:8, ty] -= 3.0 / rt.CMU_UNIT_M                                      # 3 m down
    r = rt.retarget(m, H, T, rt.RetargetConfig(fps=None, keep_trajectory=True))
    assert r.info["dropped_below_floor"] == 8
    np.testing.assert_array_equal(r.info["source_frames"], np.arange(8, 200))
    np.testing.assert_allclose(r.rotations, ref.rotations[8:], atol=1e-12)
    np.testing.assert_allclose(r.root_position, ref.root_position[8:], atol=0.01)  # grounding barely moves
    heads, tails = sk.pose_skeleton(H, T, r.rotations, r.root_position)
    assert np.concatenate([heads, tails], 1)[..., 2].min() > -0.08
    kept = rt.retarget(m, H, T, rt.RetargetConfig(fps=None, keep_trajectory=True, below_floor_m=0))
    assert kept.n_frames == 200
    assert rt.below_floor(np.array([0.0, 0.02, -0.4, -2.0, 0.05])).tolist() == [False] * 3 + [True, False]
