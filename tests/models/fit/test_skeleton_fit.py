"""Skeleton fit (eq. 3): exact part centres -> the true joints; noise is reduced; priors leave true poses alone."""

from __future__ import annotations

import numpy as np
import pytest

from models.body.parts import part_targets
from models.body.rotations import rotvec_to_matrix
from models.body.skeleton import h36m_from_bones, pose_skeleton
from models.fit.skeleton_fit import (
    FREE_BONES,
    N_PARAMS,
    SkeletonFitter,
    SkeletonPrior,
    fit_subject_skeleton,
    joint_estimates,
    params_from_pose,
    skeleton_lengths,
)
from tests.shared_paths import SHARED, USING_VENDORED, requires_shared


@pytest.fixture(scope="module")
def prior(body_model):
    return SkeletonPrior.from_body(body_model)


@pytest.fixture(scope="module")
def frames(body_model):
    """(rest heads, tails, rotations, root) of a random subject over every built-in motion, every 8th frame."""
    from datagen.mocap.motions import builtin_motions

    rng = np.random.default_rng(0)
    h, t = body_model.bones(body_model.sample_coefficients(rng))
    out = []
    for m in builtin_motions():
        for f in range(0, m.n_frames, 8):
            out.append((m.rotations[f], m.root_position[f]))
    return h, t, out


def _truth(h, t, R, root):
    ph, pt = pose_skeleton(h, t, R, root)
    return part_targets(ph, pt), h36m_from_bones(ph, pt)


def test_rodrigues_matches_scipy():
    from scipy.spatial.transform import Rotation

    r = np.random.default_rng(1).normal(0, 1.5, (50, 3))
    r[0] = 0
    r[1] = 1e-10
    np.testing.assert_allclose(rotvec_to_matrix(r), Rotation.from_rotvec(r).as_matrix(), atol=1e-12)


def test_prior_radii_and_frames_are_plausible(prior):
    assert np.all((prior.radii > 0.015) & (prior.radii < 0.15))
    f = prior.limit_frames
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", f, f), np.tile(np.eye(3), (31, 1, 1)), atol=1e-9)


def test_true_poses_are_not_penalised(prior, frames):
    h, t, poses = frames
    fitter = SkeletonFitter(prior, h, t)
    for R, root in poses:
        pen = fitter.penalties(params_from_pose(R, root))
        assert pen["intersection"].max() < 1e-3
        assert pen["limits"].max() < 1e-6, [FREE_BONES[i] for i in np.flatnonzero(pen["limits"].max(1) > 0)]


def test_exact_centres_recover_the_true_joints(prior, frames):
    h, t, poses = frames
    fitter = SkeletonFitter(prior, h, t)
    errs = []
    for k, (R, root) in enumerate(poses):
        centres, gt = _truth(h, t, R, root)
        # Every other frame without an orientation estimate: the root stage must find it alone.
        res = fitter.fit(centres, orientation=R[0] if k % 2 == 0 else None)
        errs.append(np.linalg.norm(res.joints - gt, axis=1).mean())
    assert np.mean(errs) < 0.003, np.round(np.array(errs) * 1000, 1)
    assert np.max(errs) < 0.01


def test_a_good_estimate_stays_good(prior, frames):
    """Centres off by 5 mm: the fit lands within a few mm of the truth, never far worse than its input."""
    h, t, poses = frames
    fitter = SkeletonFitter(prior, h, t)
    rng = np.random.default_rng(2)
    for R, root in poses[::3]:
        centres, gt = _truth(h, t, R, root)
        noisy = centres + rng.normal(0, 0.005, centres.shape)
        before = np.linalg.norm(joint_estimates(noisy) - gt, axis=1).mean()
        after = np.linalg.norm(fitter.fit(noisy, orientation=R[0]).joints - gt, axis=1).mean()
        assert after < max(before, 0.006) + 0.002


def test_noisy_centres_are_improved(prior, frames):
    h, t, poses = frames
    fitter = SkeletonFitter(prior, h, t)
    rng = np.random.default_rng(3)
    before, after = [], []
    for R, root in poses[::2]:
        centres, gt = _truth(h, t, R, root)
        noisy = centres + rng.normal(0, 0.03, centres.shape)
        before.append(np.linalg.norm(joint_estimates(noisy) - gt, axis=1).mean())
        after.append(np.linalg.norm(fitter.fit(noisy, orientation=R[0]).joints - gt, axis=1).mean())
    assert np.mean(after) < 0.7 * np.mean(before), (np.mean(before), np.mean(after))


def test_subject_skeleton_from_joint_estimates(prior, body_model, frames):
    rng = np.random.default_rng(4)
    c_true = body_model.sample_coefficients(rng)
    h, t = prior.skeleton(c_true)
    _, _, poses = frames
    joints = np.stack([_truth(h, t, R, root)[1] for R, root in poses[:10]])
    c = fit_subject_skeleton(prior, joints + rng.normal(0, 0.005, joints.shape))
    hf, tf = prior.skeleton(c)
    true_len = skeleton_lengths(h36m_from_bones(h, t))
    assert np.abs(skeleton_lengths(h36m_from_bones(hf, tf)) - true_len).mean() < 0.01
    h0, t0 = prior.skeleton()
    assert np.abs(skeleton_lengths(h36m_from_bones(hf, tf)) - true_len).mean() < \
        np.abs(skeleton_lengths(h36m_from_bones(h0, t0)) - true_len).mean()


CMU_DIR = SHARED / "mocap" / "cmu"


@requires_shared("mocap/cmu/mb_verbatim")
def test_cmu_mocap_is_not_penalised(prior, body_model):
    """Real captured poses (every CMU file, every naming scheme, every 12th frame at 30 fps) sit inside the
    joint limits, on the body model's mean skeleton (the limits were derived on the base mesh: the
    margin covers the difference); the MotionBuilder files hardly self-intersect."""
    from datagen.mocap.motions import motion_source

    h, t = body_model.bones()
    fitter = SkeletonFitter(prior, h, t)
    n, worst, inter = 0, (0.0, None), []
    for folder in sorted(p for p in CMU_DIR.iterdir() if p.is_dir()):
        motions, errors = motion_source(str(folder), rest_heads=h, rest_tails=t)
        assert motions and not errors, (folder, errors)
        for m in motions:
            for f in range(0, m.n_frames, 12):
                pen = fitter.penalties(params_from_pose(m.rotations[f], m.root_position[f]))
                n += 1
                if pen["limits"].max() > worst[0]:
                    worst = (pen["limits"].max(), (m.name, f, FREE_BONES[int(pen["limits"].max(1).argmax())]))
                if folder.name == "mb_verbatim" and f < 300:
                    inter.append((pen["intersection"].max(), m.name, f))
    assert n > (60 if USING_VENDORED else 1500)  # the vendored subset: 10 files, some cut short
    assert worst[0] < 1e-6, worst
    # Self-intersection (not derived from data): the cylinders are coarse where real limbs touch the
    # body. Measured on the first 10 s of every mb_verbatim file: 0 in 95 % of the frames, at most
    # 5.2 cm (05_11 dance, arms folded; 05_08, 02_07 swordplay ~4 cm; the 2008 files 01_01 / 01_03 < 1 cm).
    depth = np.array([d for d, _, _ in inter])
    assert np.percentile(depth, 95) < 0.005 and depth.max() < 0.06, sorted(inter)[-5:]
    assert max(d for d, name, _ in inter if name in ("01_01", "01_03")) < 0.01


def _limit_penalty(fitter, R):
    return fitter.penalties(params_from_pose(R, np.zeros(3)))["limits"]


def test_impossible_poses_are_penalised(prior, body_model):
    """The data-derived limits still say no: knees bent backwards or sideways, elbows hyperextended, a
    head turned round, a forearm twisted past its range (the left and the mirrored right side alike)."""
    from datagen.mocap.motions import ELBOW_AXIS_L, ELBOW_AXIS_R, ELBOW_REST_DEG
    from models.body.skeleton import BONE_INDEX, BONES

    h, t = body_model.bones()
    fitter = SkeletonFitter(prior, h, t)
    eye = np.tile(np.eye(3), (len(BONES), 1, 1))
    assert _limit_penalty(fitter, eye).max() == 0.0                             # the rest pose is fine

    def rot(axis, deg):
        return rotvec_to_matrix(np.radians(deg) * np.asarray(axis, float) / np.linalg.norm(axis))

    knee_l, knee_r = (prior.limit_frames[BONE_INDEX[b]][0] for b in ("LeftLeg", "RightLeg"))   # flexion axes
    d_l = t[BONE_INDEX["LeftForeArm"]] - h[BONE_INDEX["LeftForeArm"]]
    d_r = t[BONE_INDEX["RightForeArm"]] - h[BONE_INDEX["RightForeArm"]]
    cases = {   # (bone, rotation, the smallest penalty expected, radians)
        "left knee bent backwards 90 deg": ("LeftLeg", rot(knee_l, -90), 1.0),
        "right knee bent backwards 90 deg": ("RightLeg", rot(knee_r, -90), 1.0),
        "left knee bent sideways 45 deg": ("LeftLeg", rot([0, 1, 0], 45), 0.4),
        "right knee bent sideways 45 deg": ("RightLeg", rot([0, 1, 0], -45), 0.4),
        "left elbow hyperextended 30 deg": ("LeftForeArm", rot(ELBOW_AXIS_L, ELBOW_REST_DEG + 30), 0.3),
        "right elbow hyperextended 30 deg": ("RightForeArm", rot(ELBOW_AXIS_R, ELBOW_REST_DEG + 30), 0.3),
        "left forearm twisted 90 deg": ("LeftForeArm", rot(d_l, 90), 0.5),
        "right forearm twisted -90 deg": ("RightForeArm", rot(d_r, -90), 0.5),
        "head turned 150 deg": ("Head", rot([0, 0, 1], 150), 1.0),
        "spine bent backwards 90 deg": ("LowerBack", rot([1, 0, 0], -90), 0.3),
    }
    for name, (bone, R, least) in cases.items():
        pose = eye.copy()
        pose[BONE_INDEX[bone]] = R
        pen = _limit_penalty(fitter, pose)
        assert pen.max() > least, (name, pen.max(), FREE_BONES[int(pen.max(1).argmax())])
    # the same bends within the captured range are not penalised
    for bone, R in (("LeftLeg", rot(knee_l, 120)), ("RightLeg", rot(knee_r, 120)),
                    ("LeftForeArm", rot(ELBOW_AXIS_L, ELBOW_REST_DEG - 130)),
                    ("LeftForeArm", rot(ELBOW_AXIS_L, ELBOW_REST_DEG)),           # straight arm
                    ("Head", rot([0, 0, 1], 20))):
        pose = eye.copy()
        pose[BONE_INDEX[bone]] = R
        assert _limit_penalty(fitter, pose).max() < 1e-9, bone


def test_joint_limits_file_is_data_with_provenance(tmp_path):
    """The shipped table names its files (all of the CMU set) and margin, contains the data ranges and the
    rest pose; the loader refuses malformed files with the file and the field."""
    import json

    from models.fit import skeleton_fit as sf

    doc = json.loads(sf.JOINT_LIMITS_FILE.read_text())
    prov = doc["provenance"]
    assert prov["mirrored"] and prov["n_files"] == len(prov["files"]) >= 79 and prov["n_frames"] > 50000
    assert prov["margin_rad"] > 0
    for b in sf.LIMITED_BONES:
        lim, data = np.array(doc["limits"][b]), np.array(doc["data_range"][b])
        assert np.all(lim[:, 0] <= np.minimum(data[:, 0] - prov["margin_rad"], 0) + 1e-9), b
        assert np.all(lim[:, 1] >= np.maximum(data[:, 1] + prov["margin_rad"], 0) - 1e-9), b
        assert sf.LIMITS[b] == tuple(map(tuple, lim)), b
    bad = dict(doc, limits={**doc["limits"], "LeftLeg": [[0.5, -0.5], [0, 1], [0, 1]]})
    (tmp_path / "a.json").write_text(json.dumps(bad))
    with pytest.raises(sf.JointLimitsError, match=r"a.json: field 'limits.LeftLeg': expected 3 finite"):
        sf.load_joint_limits(tmp_path / "a.json")
    (tmp_path / "b.json").write_text(json.dumps(dict(doc, limits={"RightLeg": [[0, 1]] * 3})))
    with pytest.raises(sf.JointLimitsError, match=r"b.json: field 'limits.RightLeg'"):
        sf.load_joint_limits(tmp_path / "b.json")
    (tmp_path / "c.json").write_text(json.dumps(dict(doc, format="x")))
    with pytest.raises(sf.JointLimitsError, match=r"c.json: field 'format'"):
        sf.load_joint_limits(tmp_path / "c.json")


def test_compiled_forward_kinematics_equals_numpy(prior, frames):
    """The fit's compiled pose (Rodrigues + forward kinematics, batched) equals the numpy reference."""
    h, t, _ = frames
    fitter = SkeletonFitter(prior, h, t)
    rng = np.random.default_rng(4)
    P = rng.normal(0, 0.6, size=(9, N_PARAMS))
    P[0, 6:] = 0.0
    P[1, 6:9] = 1e-10  # Rodrigues' small-angle branch
    for a, b in zip(fitter.pose(P), fitter.pose(P, reference=True), strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_compiled_residuals_equal_numpy(prior, frames):
    """The fit's compiled residuals (every term, and the data-only stage) equal the numpy version on the
    same kinematics: the data term to the bit (an average of at most two stack rows), the rest to 1e-15."""
    h, t, _ = frames
    fast, ref = SkeletonFitter(prior, h, t), SkeletonFitter(prior, h, t, reference=True)
    ref.pose = fast.pose                # the same kinematics for both (they differ by ~1e-15 on their own)
    rng = np.random.default_rng(5)
    P = rng.normal(0, 0.6, size=(12, N_PARAMS))
    P[2, 6:] = 0.0                      # rest pose: limbs touch (intersection hinge on), no limit violated
    centres = rng.normal(0, 0.5, size=(31, 3)) + [0, 0, 1]
    sw = rng.uniform(0.2, 1.5, 31)
    fast._ref = ref._ref = P[3, 6:].reshape(-1, 3).copy()
    for terms in ((), ("intersect", "limits")):
        a = fast._residuals(P, centres, sw, terms)
        b = ref._residuals(P, centres, sw, terms)
        assert a.shape == b.shape
        np.testing.assert_array_equal(a[:, :93], b[:, :93])
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)
    n_int = b.shape[1] - 93 - 2 * 3 * (N_PARAMS - 6) // 3
    assert (b[:, 93:93 + n_int] > 0).any() and (b[:, 93 + n_int:] != 0).any()   # the hinges are exercised


def _noisy_fit_inputs(prior, frames, k, seed):
    """Part centres of frame k of the fixture with 3 cm noise, uneven weights, the true root rotation."""
    h, t, poses = frames
    R, root = poses[k]
    centres, _ = _truth(h, t, R, root)
    rng = np.random.default_rng(seed)
    return centres + rng.normal(0, 0.03, centres.shape), rng.uniform(0.1, 1.5, len(centres)), R[0]


def test_compiled_solver_equals_scipy_least_squares(prior, frames):
    """The compiled fit (MINPACK's lmder, its Jacobian and the limb aiming in numba) takes scipy's steps:
    the same parameters as ``least_squares(method="lm")`` with the numpy aiming, stage by stage.

    Why the solver's own tolerance and not bit equality: the two sum the residuals and the
    forward-difference Jacobian in different orders (step h = sqrt(eps), so a rounding difference of eps
    in a residual is eps / h ~ 1.5e-8 relative in the Jacobian), and every LM step inherits it. Where a
    termination test (relative step < xtol, relative reduction < ftol, both ``config.tol``) is borderline,
    one run takes one more step than the other: they then differ by up to the resolution the solver was
    asked for, and no less can be promised (observed 1e-7 cold and 4e-6 warm across scipy / BLAS
    releases). A missing term or a different step moves the fit by far more than xtol."""
    h, t, poses = frames
    atol = SkeletonFitter(prior, h, t).config.tol
    fast = SkeletonFitter(prior, h, t)
    slow = SkeletonFitter(prior, h, t)
    slow._compiled_lm = lambda: False          # scipy's least_squares and the numpy / scipy aiming
    assert fast._compiled_lm()
    for k in range(0, len(poses), max(1, len(poses) // 6)):
        c, w, R0 = _noisy_fit_inputs(prior, frames, k, k)
        a, b = fast.fit(c, weights=w, orientation=R0), slow.fit(c, weights=w, orientation=R0)
        np.testing.assert_allclose(a.params, b.params, rtol=0, atol=atol)
        np.testing.assert_allclose(a.stage_costs, b.stage_costs, rtol=atol)
        warm_a, warm_b = fast.fit(c, weights=w, init=a.params), slow.fit(c, weights=w, init=a.params)
        np.testing.assert_allclose(warm_a.params, warm_b.params, rtol=0, atol=atol)


def test_compiled_aim_and_rotvec_equal_numpy(prior, frames):
    """The compiled limb aiming equals the numpy loop (align_rotation, scipy's matrix -> rotvec); its
    align equals align_rotation for opposite directions too (the half-turn branch); matrix_rotvec equals
    scipy's, near 0 and pi too."""
    from scipy.spatial.transform import Rotation

    from models.body.rotations import align_rotation
    from models.body.skeleton import BONE_INDEX
    from models.fit import _kinematics_kernels as kinematics_kernels

    h, t, _ = frames
    fast, slow = SkeletonFitter(prior, h, t), SkeletonFitter(prior, h, t)
    slow._compiled_lm = lambda: False
    rng = np.random.default_rng(7)
    p = rng.normal(0, 0.3, N_PARAMS)
    targets = {ref: v + rng.normal(0, 0.05, 3) for ref, v in
               joint_estimates(rng.normal(0, 0.3, (31, 3)) + [0, 0, 1], as_refs=True).items()}
    _, stack, _ = slow.pose(p)
    arm = BONE_INDEX["LeftArm"]
    targets[("LeftForeArm", "head")] = 2 * stack[0, arm] - stack[0, BONE_INDEX["LeftForeArm"]]
    np.testing.assert_allclose(fast._aim(p, targets), slow._aim(p, targets), rtol=0, atol=1e-12)
    for u, v in (([1.0, 0, 0], [-2.0, 0, 0]), ([0.3, -0.2, 0.9], [-0.6, 0.4, -1.8]), ([0, 1.0, 0], [0, 0.5, 0]),
                 ([0.2, 0.1, -0.4], [0.5, -0.3, 0.1])):
        np.testing.assert_allclose(kinematics_kernels._align(np.array(u), np.array(v)), align_rotation(u, v),
                                   rtol=0, atol=1e-12)
    rv = np.r_[rng.normal(0, 1.0, (40, 3)), [[0, 0, 0], [1e-9, 0, 0], [np.pi - 1e-9, 0, 0], [0, 3.14159, 0]]]
    for r in rv:
        m = Rotation.from_rotvec(r).as_matrix()
        np.testing.assert_allclose(kinematics_kernels.matrix_rotvec(m), Rotation.from_matrix(m).as_rotvec(),
                                   rtol=0, atol=1e-12)


def test_jacobian_batch_equals_full_kinematics_bit_for_bit(prior, frames):
    """The solver's Jacobian batch (only the moved bone re-rotated per step) gives exactly the residuals of
    the full forward kinematics of every stepped parameter vector, for root and bone steps."""
    from models.fit import _kinematics_kernels as kinematics_kernels
    from models.fit import _lm_kernels as lm_kernels
    from models.fit.skeleton_fit import _PARENTS, _PART_REFS, _PART_W, FREE_INDEX

    h, t, _ = frames
    f = SkeletonFitter(prior, h, t)
    rng = np.random.default_rng(9)
    base = rng.normal(0, 0.4, N_PARAMS)
    free = np.arange(N_PARAMS)
    x = base + rng.normal(0, 0.1, N_PARAMS)
    centres = rng.normal(0, 0.5, (31, 3)) + [0, 0, 1]
    sw = rng.uniform(0.2, 1.5, 31)
    ref = rng.normal(0, 0.2, (len(FREE_BONES), 3))
    from models.fit.skeleton_fit import _JOINT_REFS
    from models.hull.distance import EMPTY_LOOKUP

    args = (_PART_REFS, _PART_W, f._cyl_refs, f._pair_idx, prior.radii, f._lim_frames, f._lim_limits, ref,
            _JOINT_REFS, *EMPTY_LOOKUP)
    flags = np.array([1.0, 0.5, 0.01, 1.0, 1.0, 0.0])                  # (no containment term)
    got = lm_kernels._fit_batch(x, base, free, 1e-6, f.rest_heads, f._offsets, _PARENTS, FREE_INDEX, centres, sw,
                             args, flags)
    P = np.vstack([x, x + 1e-6 * np.eye(N_PARAMS)])
    stack = kinematics_kernels.pose_batch(P, f.rest_heads, f._offsets, _PARENTS, FREE_INDEX)[1]
    want = lm_kernels.fit_residuals(P, stack, _PART_REFS, _PART_W, centres, sw, f._cyl_refs, f._pair_idx, prior.radii,
                                 f._lim_frames, f._lim_limits, ref, 1.0, 0.5, 0.01, True, True)
    assert np.array_equal(got, want)


def test_non_finite_centres_raise_scipys_error_on_the_compiled_path(prior, frames):
    """A NaN centre is not iterated on by the compiled solver: scipy's own checks raise, as on the
    reference path (the same message)."""
    h, t, _ = frames
    c, w, R0 = _noisy_fit_inputs(prior, frames, 0, 1)
    c[4, 1] = np.nan
    with pytest.raises(ValueError) as ref:
        SkeletonFitter(prior, h, t, reference=True).fit(c, weights=w, orientation=R0)
    with pytest.raises(ValueError, match=str(ref.value)):
        SkeletonFitter(prior, h, t).fit(c, weights=w, orientation=R0)


def test_a_term_the_kernel_does_not_know_runs_on_scipys_path(prior, frames, monkeypatch):
    """``lm_kernels.fit_residuals`` computes the data, intersection, limit and damping terms only: a stage
    with any other term must not run the compiled solver (it would silently leave that term out)."""

    h, t, _ = frames
    f = SkeletonFitter(prior, h, t)
    c, w, R0 = _noisy_fit_inputs(prior, frames, 0, 2)
    f.fit(c, weights=w, orientation=R0)                      # sets the damping reference

    def no_kernel(*a):
        raise AssertionError("the compiled solver ran")

    from models.fit import skeleton_fit

    monkeypatch.setattr(skeleton_fit._kernels(), "lm_fit", no_kernel)
    p, _ = f._solve(np.zeros(N_PARAMS), np.arange(N_PARAMS), c, np.ones(31), ("intersect", "containment"))
    assert np.isfinite(p).all()
    with pytest.raises(AssertionError, match="compiled solver ran"):
        f._solve(np.zeros(N_PARAMS), np.arange(N_PARAMS), c, np.ones(31), ("intersect", "limits"))


def _hull_around(joints, radius=0.09, size=0.015):
    """A VoxelGrid of balls around the given joints (J, 3) (a hull that holds the true joints)."""
    from models.hull.voxels import VoxelGrid

    origin = joints.min(0) - 0.3
    n = np.ceil((joints.max(0) + 0.3 - origin) / size).astype(int)
    ijk = np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), -1).reshape(-1, 3)
    c = origin + (ijk + 0.5) * size
    keep = np.zeros(len(c), bool)
    for p in joints:
        keep |= np.linalg.norm(c - p, axis=1) < radius
    return VoxelGrid(origin, size, ijk[keep].astype(np.int32))


def test_the_containment_stage_pulls_joints_into_the_hull(prior, frames):
    """Part centres that put a wrist outside the hull: with the hull given, the fitted joints come inside
    (no joint farther than the tolerance from a voxel); alpha_hull = 0 or no hull leaves the fit as it was;
    the compiled stage and scipy's (KD-tree distance) agree."""
    from models.fit.skeleton_fit import FitConfig
    from models.hull.distance import HullDistance

    h, t, poses = frames
    R, root = poses[5]
    centres, gt = _truth(h, t, R, root)
    hull = _hull_around(gt)
    moved = centres.copy()
    moved[[13, 14, 15, 16]] += [0.25, 0.0, 0.0]                        # the wrists' and hands' centres pushed out
    base = SkeletonFitter(prior, h, t).fit(moved, orientation=R[0])
    with_hull = SkeletonFitter(prior, h, t).fit(moved, orientation=R[0], hull=hull)
    off = SkeletonFitter(prior, h, t, config=FitConfig(alpha_hull=0.0)).fit(moved, orientation=R[0], hull=hull)
    d = HullDistance(hull)
    assert d(base.joints).max() > 0.05                                 # the plain fit follows the centres out
    assert d(with_hull.joints).max() < 0.5 * d(base.joints).max() and len(with_hull.stage_costs) == 4
    np.testing.assert_array_equal(off.params, base.params)
    scipy_fit = SkeletonFitter(prior, h, t)
    scipy_fit._compiled_lm = lambda: False
    slow = scipy_fit.fit(moved, orientation=R[0], hull=hull)
    np.testing.assert_allclose(slow.joints, with_hull.joints, atol=1e-4)
