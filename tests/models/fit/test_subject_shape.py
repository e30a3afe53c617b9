"""The subject's shape from its silhouettes: a body far from the mean is measured from its masks."""

from __future__ import annotations

import numpy as np
import pytest

from models.fit.refine import Refiner, prepare_views
from models.fit.skeleton_fit import H36M_REFS, N_PARAMS, PART_MATRIX, SkeletonPrior, fit_subject_skeleton
from models.fit.subject_shape import ShapeFrame, body_summary, fit_result, fit_subject_shape, subject_fitter
from tests.models.fit.test_refine import _cameras, _masks


@pytest.fixture(scope="module")
def prior(body_model):
    return SkeletonPrior.from_body(body_model)


class _Body:
    """The body model's mesh at shape ``coeffs`` (what ``_masks`` needs of a body)."""

    def __init__(self, body, coeffs):
        self.body, self.coeffs = body, coeffs
        self.faces, self.weights_idx, self.weights_val = body.faces, body.weights_idx, body.weights_val

    def vertices(self):
        return self.body.vertices(self.coeffs)


def test_prior_follows_the_mesh(prior, body_model):
    """Stature and radii of the linear model agree with the mesh of a shape away from the mean."""
    u = np.array([0.7, -0.5, 1.0, 0.0, 0.3, 0.0, 0.0, -1.0, 0.0, 0.5])
    c = u * prior.sigma
    assert prior.stature(c) == pytest.approx(np.ptp(body_model.vertices(c)[:, 2]), abs=0.003)
    assert prior.stature(None) == pytest.approx(np.ptp(body_model.vertices()[:, 2]), abs=1e-9)
    assert not np.allclose(prior.cylinder_radii(c), prior.radii, atol=1e-3)
    s = body_summary(prior, c)
    assert s["stature_m"] == pytest.approx(prior.stature(c), abs=1e-4)
    assert 0.3 < s["bone_lengths_m"]["left_thigh"] < 0.6


@pytest.mark.parametrize(("u0", "tol"), [(1.2, 0.16), (-1.2, 0.05)])
def test_a_tall_or_short_body_is_measured_from_its_masks(prior, body_model, u0, tol):
    """Three poses of a body 1.2 sigma of the first component from the mean (this body model: 1.47 / 1.86
    m against a 1.66 m mean), 4 views, part centres with 2 cm noise, each pose first refined on the mean
    body: the fitted stature lands within ``tol`` of the truth (the mean's error: 19 / 20 cm; measured
    14 / 2 cm: the capsule proxy overestimates a short body) and the poses' joints nearer the truth than
    the mean body's."""
    rng = np.random.default_rng(0)
    u = np.zeros(len(prior.sigma))
    u[0] = u0
    c_true = u * prior.sigma
    truth = subject_fitter(prior, c_true)
    mean = subject_fitter(prior, None)
    cams = _cameras(4)
    frames, joints_true, joints_mean = [], [], []
    for _ in range(3):
        p = np.zeros(N_PARAMS)
        p[:3] = truth.rest_heads[0]
        p[6:] = rng.normal(0.0, 0.15, N_PARAMS - 6)
        views = prepare_views(_masks(_Body(body_model, c_true), truth, p, cams), cams)
        _, stack, _ = truth.pose(p[None])
        centres = PART_MATRIX @ stack[0] + rng.normal(0.0, 0.02, (31, 3))
        refined = Refiner(mean).refine(fit_result(mean, p + rng.normal(0.0, 0.02, N_PARAMS)), centres, np.ones(31),
                                       views)
        frames.append(ShapeFrame(refined.params, centres, np.ones(31), views))
        joints_true.append(stack[0, H36M_REFS])
        joints_mean.append(refined.joints)
    c0 = fit_subject_skeleton(prior, np.stack(joints_true) + rng.normal(0.0, 0.03, (3, 17, 3)))
    coeffs, poses = fit_subject_shape(prior, frames, c0)
    err = abs(prior.stature(coeffs) - prior.stature(c_true))
    assert abs(prior.stature(None) - prior.stature(c_true)) > 0.15
    assert err < tol, (prior.stature(coeffs), prior.stature(c_true))
    fitted = subject_fitter(prior, coeffs)
    e_fit = np.mean([np.linalg.norm(fitted.pose(q[None])[1][0, H36M_REFS] - j, axis=1).mean()
                     for q, j in zip(poses, joints_true, strict=True)])
    e_mean = np.mean([np.linalg.norm(m - j, axis=1).mean() for m, j in zip(joints_mean, joints_true, strict=True)])
    assert e_fit < e_mean, (e_fit, e_mean)


def test_a_shape_taller_than_the_hull_allows_is_not_believed(prior, body_model):
    """A frame's own shape fit is kept when its stature is at most the hull's height / 0.85 (the frame's
    real hull). Above it, an upright estimate (the torso within 25 deg of vertical) is a person standing,
    so the shape is fitted again held to the hull's height (``stature=``: held within 2 cm of a target 8
    cm below what the masks say); a bent one (the hull's voxels squashed to 1 m round a torso pitched 60
    deg) is refused and keeps the body it was refined on (a folded tall body cannot be told from a
    short one standing)."""
    from models.hull.carve import carve
    from models.hull.voxels import VoxelGrid
    from models.pose.estimator import UPRIGHT_RATIO, PoseEstimator

    mean = subject_fitter(prior, None)
    cams = _cameras(4)
    est = PoseEstimator(None, None, prior)

    def frame(pitch_deg: float):
        p = np.zeros(N_PARAMS)
        p[:3] = mean.rest_heads[0]
        p[3] = np.radians(pitch_deg)
        masks = _masks(_Body(body_model, None), mean, p, cams)
        fit = fit_result(mean, p)
        return masks, carve(masks, cams, leaf_size=0.03), fit, PART_MATRIX @ mean.pose(p[None])[1][0]

    def squashed(hull):
        k = hull.ijk.copy()
        k[:, 2] = (k[:, 2] - k[:, 2].min()) * (1.0 / (np.ptp(k[:, 2]) + 1) / hull.size)
        low = VoxelGrid(hull.origin, hull.size, np.unique(np.floor(k).astype(np.int32), axis=0))
        return low, (np.ptp(low.ijk[:, 2]) + 1) * low.size

    masks, hull, fit, centres = frame(0.0)
    kept, coeffs, why = est._frame_shape(fit, centres, np.ones(31), prepare_views(masks, cams), fit.joints, hull)
    assert coeffs is not None and kept is not fit and why is None
    low, height = squashed(hull)
    assert height < 1.1 and prior.stature(coeffs) > height / UPRIGHT_RATIO
    # upright: fitted again held to the hull's height (a 1 m hull round 1.66 m masks stays refused)
    assert est._frame_shape(fit, centres, np.ones(31), prepare_views(masks, cams), fit.joints, low)[1] is None
    frames = [ShapeFrame(fit.params, centres, np.ones(31), prepare_views(masks, cams))]
    free, _ = fit_subject_shape(prior, frames, None)
    held, _ = fit_subject_shape(prior, frames, None, stature=prior.stature(free) - 0.08)
    assert abs(prior.stature(held) - (prior.stature(free) - 0.08)) < 0.02
    masks, hull, fit, centres = frame(60.0)
    low, height = squashed(hull)
    same, none, why = est._frame_shape(fit, centres, np.ones(31), prepare_views(masks, cams), fit.joints, low)
    assert none is None and same is fit
    assert why["hull_height_m"] == pytest.approx(height) and why["stature_m"] > height / UPRIGHT_RATIO
    # a warm-up whose every frame is bent: the subject's body is the mean of those frames' own fits (the
    # masks' evidence, which the hull cannot bound), not the joint-based estimate
    bent = PoseEstimator(None, None, prior)
    _, none, why = bent._frame_shape(fit, centres, np.ones(31), prepare_views(masks, cams), fit.joints, low)
    assert none is None
    bent._collected.append(fit.joints)
    refused = list(bent._bent_coeffs)
    assert len(refused) == 1 and prior.stature(refused[0]) == pytest.approx(why["stature_m"], abs=1e-4)
    assert np.array_equal(bent.finish_subject(), refused[0]) and bent.subject_source == "silhouettes of bent frames"
