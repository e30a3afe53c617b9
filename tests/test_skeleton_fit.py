"""Skeleton fit (eq. 3): exact part centres -> the true joints; noise is reduced; priors leave true poses alone."""

from __future__ import annotations

import numpy as np
import pytest

from models.parts import part_targets
from models.rotations import rotvec_to_matrix
from models.skeleton import h36m_from_bones, pose_skeleton
from models.skeleton_fit import (
    FREE_BONES,
    SkeletonFitter,
    SkeletonPrior,
    fit_subject_skeleton,
    joint_estimates,
    params_from_pose,
    skeleton_lengths,
)
from tests.shared_paths import SHARED, requires_shared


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


@requires_shared("mocap/cmu/mb_verbatim")
def test_cmu_mocap_is_not_penalised(prior, body_model):
    """Real captured poses (CMU, MotionBuilder BVH) sit inside the joint limits and do not self-intersect."""
    from datagen.mocap.motions import motion_source

    h, t = body_model.bones()
    motions, errors = motion_source(str(SHARED / "mocap/cmu/mb_verbatim"), rest_heads=h, rest_tails=t,
                                    max_frames=300)
    assert motions and not errors
    fitter = SkeletonFitter(prior, h, t)
    for m in motions:
        for f in range(0, m.n_frames, 15):
            pen = fitter.penalties(params_from_pose(m.rotations[f], m.root_position[f]))
            assert pen["limits"].max() < 1e-6, (m.name, f, pen["limits"].max(axis=1))
            assert pen["intersection"].max() < 0.01, (m.name, f, pen["intersection"])
