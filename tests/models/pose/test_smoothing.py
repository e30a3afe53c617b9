"""Temporal smoothing (Savitzky-Golay, zero-phase) and the jitter metric."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from models.pose.smoothing import jitter, savgol, smooth_motion, smooth_rotations


def test_jitter_is_the_mean_second_difference():
    t = np.arange(10.0)
    x = np.zeros((10, 2, 3))
    x[:, 0, 0] = 0.5 * t**2                           # acceleration 1 per frame^2 on one joint
    assert jitter(x) == pytest.approx(0.5)            # mean over the two joints
    assert jitter(x, fps=30.0) == pytest.approx(0.5 * 900)
    assert jitter(x[:2]) == 0.0


def test_savgol_keeps_a_quadratic_and_reduces_noise():
    t = np.linspace(0, 2, 61)
    clean = np.stack([1 + 2 * t - 0.7 * t**2, np.sin(t)], axis=1)
    assert np.allclose(savgol(clean[:, :1], 7, 2), clean[:, :1], atol=1e-12)
    noisy = clean + np.random.default_rng(0).normal(scale=0.01, size=clean.shape)
    s = savgol(noisy, 9, 2)
    assert np.abs(s - clean).mean() < 0.6 * np.abs(noisy - clean).mean()
    assert jitter(s[:, None]) < 0.2 * jitter(noisy[:, None])
    assert np.array_equal(savgol(noisy[:2], 7, 2), noisy[:2])          # too short: unchanged
    with pytest.raises(ValueError, match="odd"):
        savgol(noisy, 6, 2)


def test_rotations_are_smoothed_on_the_sphere_through_sign_flips():
    F = 40
    angle = np.linspace(0, 1.5, F)
    R = Rotation.from_rotvec(angle[:, None] * [0, 0, 1.0]).as_matrix()
    noisy = Rotation.from_rotvec(np.random.default_rng(1).normal(scale=0.03, size=(F, 3))).as_matrix() @ R
    S = smooth_rotations(noisy, 9, 2)
    assert np.allclose(S @ np.swapaxes(S, 1, 2), np.eye(3), atol=1e-9)
    err = lambda A: Rotation.from_matrix(np.swapaxes(A, 1, 2) @ R).magnitude().mean()  # noqa: E731
    assert err(S) < 0.6 * err(noisy)
    assert np.allclose(smooth_rotations(R, 7, 2), R, atol=1e-3)     # a smooth turn stays as it was


def test_smooth_motion_keeps_bone_lengths(base_skeleton):
    from datagen.mocap.motions import builtin_motions
    from models.body.skeleton import BONE_INDEX, pose_skeleton

    heads, tails = base_skeleton
    m = {m.name: m for m in builtin_motions()}["walk"]
    R, r, J = smooth_motion(heads, tails, m.rotations, m.root_position, 7, 2)
    ph, _ = pose_skeleton(heads, tails, R, r)
    a, b = BONE_INDEX["LeftLeg"], BONE_INDEX["LeftFoot"]
    shin = np.linalg.norm(ph[:, a] - ph[:, b], axis=-1)
    assert np.ptp(shin) < 1e-9 and J.shape == (m.n_frames, 17, 3)
