"""The silhouette refinement moves a wrong limb back to where the masks say it is, and is off when off."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import binary_closing

from models.body.parts import PART_INDEX
from models.body.skeleton import BONE_INDEX, H36M_NAMES, skin
from models.fit.refine import Refiner, capsule_table, prepare_views
from models.fit.skeleton_fit import FREE_BONES, N_PARAMS, PART_MATRIX, FitResult, SkeletonFitter, SkeletonPrior
from models.hull.camera import intrinsics, look_at


@pytest.fixture(scope="module")
def prior(body_model):
    return SkeletonPrior.from_body(body_model)


def _params(prior, arm_deg: float = 0.0) -> np.ndarray:
    """Rest pose standing at the origin, the left arm rotated arm_deg about the forward axis (into the torso)."""
    p = np.zeros(N_PARAMS)
    p[:3] = prior.mean_heads[0]
    k = FREE_BONES.index("LeftArm")
    p[6 + 3 * k: 9 + 3 * k] = np.radians(arm_deg) * np.array([0.0, 1.0, 0.0])
    return p


def _cameras(n: int = 4):
    K = intrinsics(260.0, 240, 200)
    return [look_at((3.5 * np.cos(a), 3.5 * np.sin(a), 1.2), (0.0, 0.0, 0.9), K=K, size=(240, 200), name=f"C{i}")
            for i, a in enumerate(np.radians(30.0) + np.arange(n) * 2 * np.pi / n)]


def _masks(body, fitter, params, cameras):
    """Masks of the skinned mesh: vertices and face centroids projected, small holes closed."""
    _, _, rot = fitter.pose(params)
    v = skin(body.vertices(), fitter.rest_heads, body.weights_idx, body.weights_val, rot[0], params[:3])
    pts = np.concatenate([v, v[body.faces].mean(axis=1)])
    out = []
    for cam in cameras:
        uv = np.floor(cam.project(pts) + 0.5).astype(int)
        m = np.zeros((cam.height, cam.width), dtype=bool)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        m[uv[ok, 1], uv[ok, 0]] = True
        out.append(binary_closing(m, iterations=1))
    return out


def _fit_result(fitter, params) -> FitResult:
    _, stack, rot = fitter.pose(params)
    from models.fit.skeleton_fit import H36M_REFS

    n = len(BONE_INDEX)
    return FitResult(rot[0], params[:3].copy(), stack[0, :n], stack[0, n:], stack[0, H36M_REFS], params.copy())


def test_capsules_cover_the_rest_body(prior, body_model):
    """The capsule proxy and the mesh it stands for agree in every view (IoU of their projections)."""
    fitter = SkeletonFitter(prior)
    p = _params(prior)
    cams = _cameras()
    ref = Refiner(fitter)
    assert capsule_table(prior.radii)[0].shape == (17, 4)
    for m, cam in zip(_masks(body_model, fitter, p, cams), cams, strict=True):
        caps = ref.render(p, cam)
        iou = (caps & m).sum() / (caps | m).sum()
        assert iou > 0.7, (cam.name, iou)


@pytest.mark.parametrize(("deg", "tol_elbow", "tol_wrist"), [(40.0, 0.05, 0.11), (-40.0, 0.05, 0.06)])
def test_a_wrong_arm_moves_back(prior, body_model, deg, tol_elbow, tol_wrist):
    """Start 40 degrees off (+40: the left arm pressed into the torso; -40: raised out of the masks), with
    the arm's part evidence agreeing with the wrong pose at low confidence (the parts the mean-shift gets
    wrong are the unsure ones): the masks pull the arm back, elbow and wrist within the stated cm of the
    truth (from 17 / 28 cm), and the silhouette residual falls below a tenth of its start."""
    fitter = SkeletonFitter(prior)
    truth, wrong = _params(prior), _params(prior, deg)
    cams = _cameras()
    views = prepare_views(_masks(body_model, fitter, truth, cams), cams)
    ref = Refiner(fitter)
    start = _fit_result(fitter, wrong)
    centres = PART_MATRIX @ fitter.pose(wrong)[1][0]
    weights = np.ones(len(centres))
    weights[[PART_INDEX[p] for p in ("L_Elbow", "L_Wrist", "LU_Arm", "LW_Arm", "L_Hand")]] = 0.2
    out = ref.refine(start, centres, weights, views)
    true_joints = _fit_result(fitter, truth).joints
    err0 = np.linalg.norm(start.joints - true_joints, axis=1)
    err1 = np.linalg.norm(out.joints - true_joints, axis=1)
    elbow, wrist = H36M_NAMES.index("left_elbow"), H36M_NAMES.index("left_wrist")
    assert err0[elbow] > 0.15 and err0[wrist] > 0.25
    assert err1[elbow] < tol_elbow and err1[wrist] < tol_wrist, err1[[elbow, wrist]]
    assert err1.mean() < 0.02
    assert ref.silhouette_cost(out.params, views) < 0.1 * ref.silhouette_cost(wrong, views)


def test_a_right_pose_stays(prior, body_model):
    """Started at the truth, the refinement stays near it: the capsules are a proxy of the mesh that drew
    the masks, so it may move a joint by up to 3.5 cm (1.2 cm on average), never far."""
    fitter = SkeletonFitter(prior)
    truth = _params(prior)
    cams = _cameras()
    views = prepare_views(_masks(body_model, fitter, truth, cams), cams)
    start = _fit_result(fitter, truth)
    out = Refiner(fitter).refine(start, PART_MATRIX @ fitter.pose(truth)[1][0], np.ones(31), views)
    moved = np.linalg.norm(out.joints - start.joints, axis=1)
    assert moved.max() < 0.04 and moved.mean() < 0.012, moved


class _UniformParts:
    def predict_proba(self, sc):
        return np.full((len(sc), 31), 1.0 / 31)


def test_the_setting_turns_the_stage_on_and_off(prior, body_model):
    """Off (or no masks given): exactly the skeleton fit; on (the default): the fit's joints are kept as
    joints_fit and the result is the refined pose."""
    from dataclasses import replace

    from models.hull.carve import carve
    from models.pose.estimator import REFINE_DEFAULT, PoseEstimator, PoseSettings, SettingsError

    fitter = SkeletonFitter(prior)
    cams = _cameras()
    masks = _masks(body_model, fitter, _params(prior), cams)
    hull = carve(masks, cams, leaf_size=0.03)
    off = PoseSettings(voxel_size=0.03, refine=False)
    assert PoseSettings().refine is REFINE_DEFAULT is True and PoseSettings.from_dict({}).refine is True
    assert PoseSettings.from_dict(off.to_dict()).refine is False
    results = {}
    for name, settings, with_masks in (("off", off, True), ("no_masks", replace(off, refine=True), False),
                                       ("on", replace(off, refine=True), True)):
        est = PoseEstimator(None, _UniformParts(), prior, runtime=settings)
        kw = {"silhouettes": masks, "cameras": cams} if with_masks else {}
        results[name] = est.estimate_hull(hull, orientation=np.zeros(3), **kw)
    base = results["off"]
    assert not base.refined and base.timings["refine"] < 1e-3
    np.testing.assert_array_equal(base.joints, base.joints_fit)
    np.testing.assert_array_equal(results["no_masks"].joints, base.joints)
    on = results["on"]
    assert on.refined and "joints_skeleton_fit" in on.to_dict() and on.to_dict()["refinement_cost"] > 0
    assert "refinement_cost" not in base.to_dict()
    np.testing.assert_array_equal(on.joints_fit, base.joints)
    assert np.abs(on.joints - base.joints).max() > 1e-4
    assert PoseSettings.from_dict(replace(off, refine=True, refine_iterations=3).to_dict()).refine_iterations == 3
    with pytest.raises(SettingsError, match="field 'refine'"):
        PoseSettings.from_dict({"refine": "yes"})


def test_an_empty_view_is_left_out(prior, body_model):
    """A view whose mask is empty (the person outside it, a failed segmentation) is dropped, so it cannot
    drag the body towards its corner: the refinement gives what the other views give."""
    fitter = SkeletonFitter(prior)
    truth = _params(prior, -20.0)
    cams = _cameras()
    masks = _masks(body_model, fitter, truth, cams)
    views = prepare_views(masks, cams)
    with_empty = prepare_views([*masks[:3], np.zeros_like(masks[3])], cams)
    assert len(with_empty.Ks) == 3 and len(views.Ks) == 4
    three = prepare_views(masks[:3], cams[:3])
    start = _fit_result(fitter, _params(prior))
    centres = PART_MATRIX @ fitter.pose(truth)[1][0]
    a = Refiner(fitter).refine(start, centres, np.ones(31), with_empty)
    b = Refiner(fitter).refine(start, centres, np.ones(31), three)
    np.testing.assert_allclose(a.joints, b.joints, atol=1e-9)


def test_a_good_track_is_kept_and_a_lost_one_dropped(prior, body_model):
    """Tracking: from a wrong start (the left arm pressed into the torso) whose arm evidence agrees with it
    at low confidence (alternatives off, so the frame's own solve stays near it), the previous frame's
    right pose is kept and the arm stays much nearer it; a lost track (the previous pose 1 m away)
    changes nothing: the frame's own solve, free of the temporal term, wins."""
    from models.fit.refine import RefineConfig

    fitter = SkeletonFitter(prior)
    truth, wrong = _params(prior), _params(prior, 40.0)
    cams = _cameras()
    views = prepare_views(_masks(body_model, fitter, truth, cams), cams)
    centres = PART_MATRIX @ fitter.pose(wrong)[1][0]
    weights = np.ones(len(centres))
    weights[[PART_INDEX[p] for p in ("L_Elbow", "L_Wrist", "LU_Arm", "LW_Arm", "L_Hand")]] = 0.2
    ref = Refiner(fitter, RefineConfig(alternatives=False))
    start = _fit_result(fitter, wrong)
    own = ref.refine(start, centres, weights, views)
    tracked = ref.refine(start, centres, weights, views, previous=truth)
    lost_prev = truth.copy()
    lost_prev[0] += 1.0
    lost = ref.refine(start, centres, weights, views, previous=lost_prev)
    true_joints = _fit_result(fitter, truth).joints
    wrist = H36M_NAMES.index("left_wrist")
    e_own = np.linalg.norm(own.joints - true_joints, axis=1)
    e_tracked = np.linalg.norm(tracked.joints - true_joints, axis=1)
    # the misread parts still pull the tracked arm (measured 7.5 cm against the frame's own 19 cm)
    assert e_own[wrist] > 0.15 and e_tracked[wrist] < 0.1 and e_tracked.mean() < 0.5 * e_own.mean(), (
        e_own[wrist], e_tracked[wrist])
    np.testing.assert_array_equal(lost.params, own.params)


def test_jacobian_rows_that_move_some_capsules_reuse_the_rest_exactly(prior, body_model):
    """A Jacobian row takes row 0's numbers for each capsule whose joints it did not move: the same as
    computing them again (checked against a row whose unmoved joints are one ulp off, so nothing is reused)."""
    from models.fit.refine import _rk
    from models.fit.skeleton_fit import _FD_STEP

    fitter = SkeletonFitter(prior)
    cams = _cameras()
    p = _params(prior, 20.0)
    views = prepare_views(_masks(body_model, fitter, _params(prior), cams), cams)
    ref = Refiner(fitter)
    X = np.vstack([p, p + _FD_STEP * np.eye(N_PARAMS)[[0, 6 + 3 * FREE_BONES.index("LeftForeArm")]]])
    _, stack, _ = fitter.pose(X)
    moved = np.any(stack[1:] != stack[0], axis=2)                  # (2, joints): a root move moves them all
    assert moved[0].all() and 0 < moved[1].sum() < 10
    nudged = stack.copy()
    nudged[2][~moved[1]] = np.nextafter(stack[2][~moved[1]], np.inf)

    def call(s):
        refs, cs, r = ref.caps
        cfg = ref.config
        return _rk().silhouette_residuals(np.ascontiguousarray(s), refs, cs, r, ref._t, views.Ks, views.Rs, views.ts,
                                          views.dists, views.sd, views.offsets, views.steps, views.sizes,
                                          views.image, views.pix, views.n_pix, float(cfg.kappa), float(cfg.inside),
                                          float(cfg.coverage), float(cfg.tolerance), True)

    fast, slow = call(stack), call(nudged)
    assert np.array_equal(fast[:2], slow[:2])
    assert np.abs(fast[2] - slow[2]).max() < 1e-9 and np.abs(fast[2]).max() > 1e-3
    assert not np.array_equal(fast[2], fast[0])                   # the forearm's capsules did move


def test_signed_distance_is_scipys_edt_of_the_mask_less_that_of_its_complement():
    from scipy.ndimage import distance_transform_edt

    from models.fit.refine import _rk

    rng = np.random.default_rng(0)
    for _ in range(60):
        h, w = rng.integers(2, 50, 2)
        m = rng.random((h, w)) < rng.uniform(0.05, 0.95)
        m[rng.integers(h), rng.integers(w)] = True
        m[rng.integers(h), rng.integers(w)] = False
        m[rng.integers(h)] = rng.random(w) < 0.5          # a row of both kinds; others may be all one kind
        got = _rk().signed_distance(m)
        assert np.array_equal(got, distance_transform_edt(m) - distance_transform_edt(~m)), (h, w)
