"""Yaw hypotheses scored by part confidence: a classifier trained in the human frame is surer at the right
yaw than at its flip, so ``resolve_yaw`` turns a front/back error around."""

from __future__ import annotations

import numpy as np
from sklearn.ensemble import RandomForestClassifier

from models.body.rotations import yaw_matrix
from models.descriptors.shape_context import DescriptorConfig, sample_voxels, shape_context
from models.pose.estimator import PoseSettings
from models.pose.yaw_hypotheses import resolve_yaw, score_yaws, yaw_candidates

CFG = DescriptorConfig(n_samples=150)


def _body(rng):
    """A body-like cloud (human frame): torso, a nose in front (+x), one arm on the left (+y); labels by region."""
    torso = rng.uniform([-0.12, -0.18, 0.0], [0.12, 0.18, 1.6], (1500, 3))
    nose = rng.uniform([0.12, -0.05, 1.35], [0.3, 0.05, 1.5], (200, 3))
    arm = rng.uniform([-0.05, 0.18, 0.8], [0.05, 0.5, 0.95], (300, 3))
    pts = np.concatenate([torso, nose, arm])
    lab = np.r_[np.where(torso[:, 0] > 0, 0, 1), np.full(200, 2), np.full(300, 3)]
    return pts, lab


def _posed(pts, yaw, shift):
    return pts @ yaw_matrix(yaw).T + shift


def test_true_yaw_beats_its_flip_and_resolve_turns_a_flip_around():
    rng = np.random.default_rng(0)
    X, y = [], []
    for _ in range(12):
        pts, lab = _body(rng)
        yaw = rng.uniform(-np.pi, np.pi)
        p = _posed(pts, yaw, [rng.uniform(-1, 1), rng.uniform(-1, 1), 0])
        idx = sample_voxels(len(p), CFG.n_samples, rng)
        X.append(shape_context(p, idx, p.mean(axis=0), yaw, config=CFG))
        y.append(lab[idx])
    clf = RandomForestClassifier(60, random_state=0).fit(np.concatenate(X), np.concatenate(y))
    wins = 0
    for k in range(6):
        pts, _ = _body(rng)
        yaw = -2.5 + k
        p = _posed(pts, yaw, [0.3, -0.2, 0])
        idx = sample_voxels(len(p), CFG.n_samples, rng)
        s = score_yaws(p, idx, [yaw, yaw + np.pi], clf, CFG, [0.0, 0.0, 0.0])
        wins += s[0] > s[1]

        class Est:
            part_model, descriptor_config, settings = clf, CFG, PoseSettings()

        angles, best, Rz, root = resolve_yaw(Est(), p, idx, [0.0, 0.0, yaw + np.pi])   # the regressor flipped
        err = np.degrees(abs((best - yaw + np.pi) % (2 * np.pi) - np.pi))
        assert err <= 30.0 + 1e-6, (yaw, best)
        assert np.allclose(Rz, yaw_matrix(best)) and angles[2] == best
        assert np.allclose(root, p.mean(axis=0))
    assert wins == 6


def test_candidates_and_continuity():
    c = yaw_candidates(3.0, (0.0, -30.0, 30.0))
    assert c[0] == 3.0 and len(c) == 6 and np.all(np.abs(c) <= np.pi)
    assert np.isclose(c[3], 3.0 + np.pi - 2 * np.pi)
    ring = yaw_candidates(0.5)                    # the default: a 30-degree ring, each yaw once
    assert len(ring) == 12 and np.allclose(np.sort(np.mod(ring - 0.5, 2 * np.pi)), np.radians(np.arange(0, 360, 30)))

    class Flat:                                   # equally sure everywhere: continuity decides
        def predict_proba(self, X):
            return np.full((len(X), 2), 0.5)

    class Est:
        part_model, descriptor_config = Flat(), CFG
        settings = PoseSettings(yaw_continuity=1.0)

    pts = np.random.default_rng(1).uniform(-0.2, 0.2, (400, 3))
    _, best, _, _ = resolve_yaw(Est(), pts, np.arange(100), [0, 0, 3.0], refine_deg=0, previous=3.0 + np.pi)
    assert np.isclose(np.cos(best - (3.0 + np.pi)), 1.0)
    _, best, _, _ = resolve_yaw(Est(), pts, np.arange(100), [0, 0, 3.0], refine_deg=0)   # no previous frame
    assert best == 3.0                            # all equal: the regressor's yaw, the first candidate, stays


def test_a_reused_estimator_does_not_carry_a_sequences_yaw_into_the_next(body_model):
    """With a continuity term, the yaw chosen on a frame pulls the next frame's; ``reset()`` (a new sequence)
    forgets it, so the next sequence's first frame starts from the regressor's own yaw."""
    from models.fit.skeleton_fit import SkeletonPrior
    from models.hull.voxels import VoxelGrid
    from models.pose.estimator import PoseEstimator

    class Flat:                                   # equally sure of every part at every yaw: continuity decides
        descriptor_config = CFG

        def predict_proba(self, X):
            return np.full((len(X), 31), 1 / 31)

    class Regressor:                              # the regressor's yaw for the next frame
        yaw = 0.0

        def predict(self, X):
            return np.array([[0.0, 0.0, self.yaw]])

    ijk = np.random.default_rng(2).integers(0, 12, (600, 3)) * [1, 1, 5]
    hull = VoxelGrid(np.array([-0.18, -0.18, 0.0]), 0.03, ijk.astype(np.int32))
    reg = Regressor()
    est = PoseEstimator(reg, Flat(), SkeletonPrior.from_body(body_model),
                        subject_coeffs=np.zeros(body_model.n_components),
                        runtime=PoseSettings(yaw_hypotheses=True, yaw_continuity=1.0, yaw_refine_deg=0.0))

    def yaw_of_next_frame(yaw):
        reg.yaw = yaw
        return est.estimate_hull(hull, sample_index=np.arange(100)).orientation[2]

    assert np.isclose(yaw_of_next_frame(2.5), 2.5)                 # sequence A ends facing 2.5 rad
    assert np.isclose(yaw_of_next_frame(-0.5), 2.5)                # same sequence: the jump is refused
    est.reset()
    assert np.isclose(yaw_of_next_frame(-0.5), -0.5)               # sequence B: nothing carried over
    assert est._previous_yaw is not None and np.isclose(est._previous_yaw, -0.5)
