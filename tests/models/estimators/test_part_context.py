"""The part forest's context stage: its features, its fit, its file, and refusing a forged one."""

from __future__ import annotations

import numpy as np
import pytest

from models.body.parts import N_PARTS
from models.descriptors.part_context import ContextConfig, context_features
from models.descriptors.voxel_features import VoxelFeatureConfig
from models.estimators.part_classifier import PartClassifier


def _frame(rng, n=300):
    pts = np.column_stack([rng.uniform(0, 0.4, n), rng.uniform(0, 0.3, n), rng.uniform(0, 1.6, n)])
    return pts


def test_context_features_means_and_shares():
    rng = np.random.default_rng(0)
    pts = _frame(rng)
    cfg = ContextConfig()
    p = np.zeros((len(pts), N_PARTS))
    p[:, 4] = 1.0                                          # every voxel sure of one part
    F = context_features(p, pts, np.ones((len(pts), 2)), cfg)
    assert F.shape == (len(pts), cfg.dim(N_PARTS, 2)) and F.dtype == np.float32
    blocks = F[:, N_PARTS:-2].reshape(len(pts), -1, N_PARTS + 1)
    own = blocks[:, [0, 5]]                                 # the boxes at the voxel's own cell hold it
    np.testing.assert_allclose(own[:, :, 4], 1.0, rtol=1e-6)
    np.testing.assert_allclose(own[:, :, :N_PARTS].sum(axis=2), 1.0, rtol=1e-6)
    assert (own[:, :, N_PARTS] > 0).all() and (F[:, -2:] == 1).all()
    # above and below: the part of the voxels there, the lowest voxel has none below
    p = np.zeros((len(pts), N_PARTS))
    p[np.arange(len(pts)), (pts[:, 2] > 0.8).astype(int)] = 1.0
    F = context_features(p, pts, None, cfg).reshape(len(pts), -1)
    blocks = F[:, N_PARTS:].reshape(len(pts), -1, N_PARTS + 1)
    low = np.argmin(pts[:, 2])
    assert blocks[low, 1, N_PARTS] == 0                    # offsets[0] = -18 cm: nothing below the lowest
    mid = np.flatnonzero((pts[:, 2] > 0.74) & (pts[:, 2] < 0.78) & (blocks[:, 4, N_PARTS] > 0))
    assert len(mid) > 3 and (blocks[mid, 4, 1] == 1).all()       # 18 cm up: the upper part only
    assert (blocks[mid, 0, 0] > 0.5).all()                       # its own box: mostly the lower part


def test_context_features_translation_and_order():
    rng = np.random.default_rng(1)
    pts = _frame(rng)
    p = rng.dirichlet(np.ones(N_PARTS), len(pts))
    cfg = ContextConfig()
    F = context_features(p, pts, None, cfg)
    np.testing.assert_allclose(context_features(p, pts + [3.0, -2.0, 0.5], None, cfg), F, rtol=1e-4, atol=1e-6)
    perm = rng.permutation(len(pts))
    np.testing.assert_allclose(context_features(p[perm], pts[perm], None, cfg), F[perm], rtol=1e-5, atol=1e-7)


def test_context_config_checks():
    with pytest.raises(ValueError, match="'boxes'"):
        ContextConfig(boxes=(0.01,))                       # a 3 mm grid: memory a model file must not ask for
    with pytest.raises(ValueError, match="'boxes'"):
        ContextConfig(boxes=())
    with pytest.raises(ValueError, match="'offsets'"):
        ContextConfig(offsets=(2.0,))
    with pytest.raises(ValueError, match="unknown"):
        ContextConfig.from_dict({"radius": 1})
    assert ContextConfig.from_dict(ContextConfig().to_dict()) == ContextConfig()


def _fitted(rng, tmp_path=None):
    fcfg = VoxelFeatureConfig()
    n = 400
    y = rng.integers(0, 6, n)
    X = np.hstack([rng.gamma(0.5, 1.0, (n, 1600)) + y[:, None] * 0.05, rng.standard_normal((n, fcfg.dim))])
    clf = PartClassifier(kind="rf", rf_params={"n_estimators": 5}, n_jobs=1).fit(X, y, voxel_features=fcfg.to_dict())
    pts = _frame(rng, n)
    cfg = ContextConfig()
    F = context_features(clf.predict_proba(X), pts, X[:, 1600:1600 + fcfg.n_features], cfg)
    clf.fit_context(F, y, cfg, params={"n_estimators": 4})
    return clf, X, pts


def test_context_stage_round_trips_and_changes_the_labels(tmp_path):
    from models.store import artifacts

    rng = np.random.default_rng(2)
    clf, X, pts = _fitted(rng)
    assert clf.has_context and len(clf.context_.estimators_) == 4
    p1, p2 = clf.predict_proba(X), clf.predict_parts(X, pts)
    assert p2.shape == (len(X), N_PARTS) and not np.array_equal(p1, p2)
    np.testing.assert_allclose(p2.sum(axis=1), 1)
    artifacts.save(clf, "parts_rf", tmp_path)
    for runtime in (False, True):
        loaded, _ = artifacts.load("parts_rf", root=tmp_path, runtime=runtime)
        assert loaded.has_context
        np.testing.assert_array_equal(loaded.predict_parts(X, pts), p2)
    refit = PartClassifier(kind="rf", rf_params={"n_estimators": 5}, n_jobs=1).fit(
        X, np.zeros(len(X), dtype=int) + (np.arange(len(X)) % 3), voxel_features=VoxelFeatureConfig().to_dict())
    assert not refit.has_context                       # a new first stage drops the old context stage


def test_forged_context_stage_is_refused(tmp_path):
    from sklearn.ensemble import RandomForestClassifier

    from models.store import artifacts
    from models.store.artifacts import ArtifactFormatError

    rng = np.random.default_rng(3)
    clf, X, pts = _fitted(rng)
    clf.context_ = RandomForestClassifier(n_estimators=2).fit(rng.standard_normal((50, 7)), rng.integers(0, 3, 50))
    artifacts.save(clf, "parts_rf", tmp_path)
    with pytest.raises(ArtifactFormatError, match="context_.n_features_in_"):
        artifacts.load("parts_rf", root=tmp_path)


def test_compiled_box_sums_equal_numpy_to_the_bit():
    rng = np.random.default_rng(4)
    pts = _frame(rng, 800) + [0.0, 0.0, 0.4]
    p = rng.dirichlet(np.ones(N_PARTS), len(pts))
    cfg = ContextConfig(boxes=(0.135, 0.2), offsets=(-0.1, 0.05, 0.18))
    np.testing.assert_array_equal(context_features(p, pts, None, cfg),
                                  context_features(p, pts, None, cfg, reference=True))
