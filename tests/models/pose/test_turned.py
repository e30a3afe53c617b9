"""The upside-down hypothesis: the turned hull maps exactly, and an inverted person read as upright is
estimated the right way up, while an upright one is left as it is."""

from __future__ import annotations

from time import perf_counter

import numpy as np
import pytest

from models.body.rotations import euler_xyz_to_matrix
from models.fit.skeleton_fit import FREE_BONES, H36M_REFS, N_PARAMS, PART_MATRIX, SkeletonFitter, SkeletonPrior
from models.hull.carve import carve
from models.hull.voxels import VoxelGrid
from models.pose import estimator as estimator_mod
from models.pose import turned
from models.pose.estimator import PoseEstimator, PoseSettings, SettingsError
from tests.models.fit.test_refine import _cameras, _masks


@pytest.fixture(scope="module")
def prior(body_model):
    return SkeletonPrior.from_body(body_model)


def _hull(rng, n=400) -> VoxelGrid:
    ijk = np.unique(rng.integers(0, 40, (n, 3)) + np.array([7, -3, 2]), axis=0)
    return VoxelGrid(np.array([-0.4, 0.3, 0.05]), 0.015, ijk)


def test_the_turned_hull_is_the_hull_turned_over_row_for_row():
    hull = _hull(np.random.default_rng(0))
    t, d = turned.turn_hull(hull)
    np.testing.assert_allclose(t.centres(), hull.centres() @ turned.HALF_TURN.T + d, atol=1e-12)
    assert t.ijk[:, 2].min() == hull.ijk[:, 2].min()                  # the lowest level stays the floor
    np.testing.assert_array_equal(t.ijk[:, 0], hull.ijk[:, 0])
    np.testing.assert_allclose(turned.turn_back_points(t.centres(), d), hull.centres(), atol=1e-12)
    twice, _ = turned.turn_hull(t)
    np.testing.assert_array_equal(twice.ijk, hull.ijk)


def test_a_pose_turned_back_is_the_turned_pose_turned_back(prior):
    """Posing the turned-back parameters gives every bone's head and tail turned back, and the body's
    orientation maps the same way (an involution)."""
    fitter = SkeletonFitter(prior)
    rng = np.random.default_rng(1)
    p = rng.normal(scale=0.3, size=N_PARAMS)
    p[:3] = [0.2, -0.4, 1.1]
    d = np.array([0.0, 0.7, 1.9])
    _, stack, _ = fitter.pose(p)
    _, back, _ = fitter.pose(turned.turn_back_params(p, d))
    np.testing.assert_allclose(back[0], turned.turn_back_points(stack[0], d), atol=1e-12)
    a = np.array([0.4, -0.3, 2.0])
    np.testing.assert_allclose(euler_xyz_to_matrix(turned.turn_orientation(a)),
                               turned.HALF_TURN @ euler_xyz_to_matrix(a), atol=1e-14)
    np.testing.assert_allclose(turned.turn_orientation(turned.turn_orientation(a)), a, atol=1e-12)


def test_the_setting_is_a_checked_bool():
    assert PoseSettings().turn_hypothesis is True
    assert PoseSettings.from_dict(PoseSettings(turn_hypothesis=False).to_dict()).turn_hypothesis is False
    with pytest.raises(SettingsError, match="field 'turn_hypothesis'"):
        PoseSettings.from_dict({"turn_hypothesis": "yes"})


def test_upside_down():
    assert turned.upside_down([np.pi, 0.0, 0.3]) and turned.upside_down([0.0, 2.0, 0.0])
    assert not turned.upside_down([0.3, -0.2, 3.0]) and not turned.upside_down([1.5, 0.0, 0.0])


def test_the_gate_and_the_choice():
    unsure = np.full((10, 31), 1.0 / 31)
    sure = np.eye(31)[np.arange(10)] * 0.9 + 0.1 / 31
    assert turned.unsure(unsure) and not turned.unsure(sure)
    half = 0.5 * unsure + 0.5 * sure
    hands, head = np.ones((17, 3)), np.ones((17, 3))
    hands[16, 2] = head[10, 2] = 0.1
    assert turned.on_hands(hands) and not turned.on_hands(head)
    assert turned.keep_turned(unsure, unsure, 1.0, 0.5, hands)
    assert not turned.keep_turned(unsure, unsure, 0.5, 1.0, hands)                  # explains the masks worse
    assert not turned.keep_turned(sure, half, 1.0, 0.5, hands)                      # much less sure
    assert not turned.keep_turned(unsure, unsure, 1.0, 0.5, head)                   # on its head


class _ReadsUpright:
    """A part classifier that reads every hull as a person standing: each voxel takes the parts of the
    upright body (:func:`_rest`) nearest to it in (lateral offset from the hull's centre, height above its lowest
    cell), softly, never sure (top probability <= 0.42, so the turned hypothesis is tried). Its inputs are
    the voxels' positions (``part_inputs_for`` patched): it stands in for a classifier whose features
    include heights, the failure the hypothesis is for."""

    def __init__(self, prior):
        _, stack, _ = SkeletonFitter(prior).pose(_rest(prior))
        c = PART_MATRIX @ stack[0]
        body = stack[0]
        self.ref = np.c_[c[:, 0] - 0.5 * (body[:, 0].max() + body[:, 0].min()), c[:, 2] - body[:, 2].min()]

    def predict_proba(self, x):
        d2 = ((x[:, None, :] - self.ref[None]) ** 2).sum(axis=2)
        soft = np.exp(-(d2 - d2.min(axis=1, keepdims=True)) / (2 * 0.06 ** 2))
        soft /= soft.sum(axis=1, keepdims=True)
        return 0.4 * soft + 0.6 / 31


def _positions(model, sc, hull, rows):
    c = hull.centres()
    mid = 0.5 * (c[:, 0].max() + c[:, 0].min())
    return np.c_[c[rows, 0] - mid, c[rows, 2] - c[:, 2].min() + 0.5 * hull.size]


def _rest(prior, inverted: bool = False) -> np.ndarray:
    """The rest body with both arms raised over the head (a Y); inverted: turned half a turn about x, on
    its hands."""
    p = np.zeros(N_PARAMS)
    p[:3] = prior.mean_heads[0]
    for bone, sign in (("LeftArm", -1.0), ("RightArm", 1.0)):
        k = FREE_BONES.index(bone)
        p[6 + 3 * k: 9 + 3 * k] = sign * 2.0 * np.array([0.0, 1.0, 0.0])
    if inverted:
        p[3] = np.pi
        p[2] = prior.mean_heads[:, 2].max() - prior.mean_heads[0, 2] + 0.6
    return p


class _RegressesUpright:
    """An orientation regressor that reads every hull as a person standing, facing +x."""

    def predict(self, x):
        return np.zeros((len(x), 3))


@pytest.mark.parametrize(("inverted", "given"), [(True, True), (True, False), (False, False)])
def test_an_inverted_person_is_estimated_the_right_way_up(prior, body_model, monkeypatch, inverted, given):
    """An inverted person on their hands whose labels (and regressed orientation) read them as standing:
    the upright estimate is far off (> 0.3 m per joint); with the hypothesis the turned estimate is kept,
    within 7 cm,
    with the orientation given or regressed. A person standing keeps the frame's own estimate, unchanged
    by the setting, though the hypothesis is tried (the labels are unsure)."""
    monkeypatch.setattr(estimator_mod, "part_inputs_for", _positions)
    tried = []
    keep = turned.keep_turned
    monkeypatch.setattr(turned, "keep_turned", lambda *a: tried.append(keep(*a)) or tried[-1])
    fitter = SkeletonFitter(prior)
    truth = _rest(prior, inverted)
    cams = _cameras()
    masks = _masks(body_model, fitter, truth, cams)
    hull = carve(masks, cams, leaf_size=0.02)
    true_joints = fitter.pose(truth)[1][0, H36M_REFS]
    out = {}
    for on in (True, False):
        est = PoseEstimator(_RegressesUpright(), _ReadsUpright(prior), prior, runtime=PoseSettings(
            voxel_size=0.02, min_prob=(0.03,) * 31, turn_hypothesis=on))     # min_prob: drop the uniform floor
        t0 = perf_counter()
        res = est.estimate_hull(hull, orientation=np.array([np.pi, 0.0, 0.0]) if given else None,
                                silhouettes=masks, cameras=cams)
        assert res.timings["total"] <= perf_counter() - t0        # the turned pass's stages counted once
        out[on] = (res, np.linalg.norm(res.joints - true_joints, axis=1).mean())
    (with_turn, err_on), (without, err_off) = out[True], out[False]
    assert not without.turned and "turned" not in without.to_dict()
    if inverted:
        assert err_off > 0.3, err_off
        assert with_turn.turned and with_turn.to_dict()["turned"] is True
        assert err_on < 0.07, err_on
        assert euler_xyz_to_matrix(with_turn.orientation)[2, 2] < -0.999          # upside down
    else:
        assert not with_turn.turned and tried == [False]
        np.testing.assert_array_equal(with_turn.joints, without.joints)
