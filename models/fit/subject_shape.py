"""The subject's own body from its silhouettes: the body model's shape coefficients fitted to the masks.

Every person otherwise gets the mean skeleton (or one fitted to the mean-shift joint estimates, which
are noisy and biased towards the training bodies). Here the 10 PCA shape coefficients -- through the
rest skeleton (bone lengths) and the cylinder radii (girth, ``SkeletonPrior.cylinder_radii``) -- are
fitted so that the capsule body of the refinement (``models.fit.refine``) explains the masks of a few
frames at once, together with those frames' poses (a shape alone cannot leave a pose that bent the
knees to fit the wrong leg length), against the refinement's residuals (silhouettes, part evidence,
self-intersection) plus a ridge ``ShapeConfig.ridge`` x (c / sigma) per frame -- the population prior,
so that what the masks do not see stays at the mean.

One frame seen by many cameras moves the coefficients too (its masks fix bone lengths and girth); few
views and one frame move them less (the ridge holds them). The start is the joint-based estimate
(``fit_subject_skeleton``).

Measured (one frame per solve, as ``PoseEstimator`` runs it): on the CMU default's val split (first 60
frames, GT orientation) the refined joints 76.8 mm on the mean body -> 60.0 mm with each frame's own
shape, the stature error 207 -> 48 mm. On synthetic masks of a body 1.2 sigma from the mean (3 poses, 4
views, ``tests/models/fit/test_subject_shape.py``) a tall body's stature lands within 2 cm, a short one
14 cm too tall (1.47 -> 1.61 m: the capsule proxy favours a larger body). ~0.1-0.3 s for 3-4 frames.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from models.body.skeleton import BONES
from models.fit.lm import levenberg_marquardt
from models.fit.refine import RefineConfig, Refiner, Views
from models.fit.skeleton_fit import _FD_STEP, H36M_REFS, FitConfig, FitResult, SkeletonFitter, SkeletonPrior

#: Bones whose rest lengths the outputs report (metres), by a readable name.
REPORTED_BONES: dict[str, str] = {
    "left_thigh": "LeftUpLeg", "left_shin": "LeftLeg", "right_thigh": "RightUpLeg", "right_shin": "RightLeg",
    "left_upper_arm": "LeftArm", "left_forearm": "LeftForeArm", "right_upper_arm": "RightArm",
    "right_forearm": "RightForeArm",
}


#: Residual weight (per metre of stature difference) of a stature the fit is held to.
STATURE_WEIGHT = 20.0


@dataclass(frozen=True)
class ShapeConfig:
    """ridge: residual (metres) per sigma of each coefficient and frame (the prior's pull to the mean);
    iterations: Levenberg-Marquardt steps (Jacobians) of the joint solve; part_weight / tolerance: the
    refinement's part-evidence weight and free coverage margin (metres) during the solve (the part
    centres are noisy: at weight 1 they hold the shape nearer the training bodies; CMU default, val
    split, GT orientation, 60 frames, one frame per solve: joints 60.0 mm at 0.3, 61.7 at 1; a 1 cm
    margin 60.8 mm); max_frames: frames used (evenly spread over those given; the dense normal equations
    grow as (10 + 66 frames)^2); max_sigma: coefficients are clipped to +-this many sigma (the body
    model's range of plausible people)."""

    ridge: float = 0.02
    iterations: int = 10
    max_sigma: float = 2.0
    part_weight: float = 0.3
    tolerance: float = 0.0
    max_frames: int = 4


@dataclass
class ShapeFrame:
    """One frame's evidence for the shape fit: its pose (N_PARAMS,), part centres (31, 3) with their
    confidence weights (31,), and silhouette views (``refine.prepare_views``)."""

    params: np.ndarray
    centres: np.ndarray
    weights: np.ndarray
    views: Views


def subject_fitter(prior: SkeletonPrior, coeffs, config: FitConfig | None = None,
                   reference: bool = False) -> SkeletonFitter:
    """A skeleton fitter on the body of shape ``coeffs`` (None: the mean): its rest skeleton and radii."""
    stature = prior.stature(coeffs)
    scale = 1.0 if stature is None or coeffs is None else stature / prior.stature(None)
    return SkeletonFitter(prior, *prior.skeleton(coeffs), config, reference=reference,
                          radii=prior.cylinder_radii(coeffs), scale=scale)


def body_summary(prior: SkeletonPrior, coeffs) -> dict:
    """What the outputs say about the subject's body: stature and rest bone lengths (metres)."""
    heads, tails = prior.skeleton(coeffs)
    lengths = np.linalg.norm(tails - heads, axis=1)
    stature = prior.stature(coeffs)
    return {"stature_m": None if stature is None else round(stature, 4),
            "bone_lengths_m": {k: round(float(lengths[BONES.index(b)]), 4) for k, b in REPORTED_BONES.items()},
            "shape_coeffs": None if coeffs is None else np.round(np.asarray(coeffs, dtype=np.float64), 6).tolist()}


def fit_result(fitter: SkeletonFitter, params: np.ndarray) -> FitResult:
    """The FitResult of ``params`` (N_PARAMS,) on ``fitter``'s body."""
    _, stack, rot = fitter.pose(params)
    n = len(BONES)
    return FitResult(rot[0], params[:3].copy(), stack[0, :n], stack[0, n:], stack[0, H36M_REFS], params.copy())


def fit_subject_shape(prior: SkeletonPrior, frames: list[ShapeFrame], coeffs0=None,
                      fit_config: FitConfig | None = None, refine_config: RefineConfig | None = None,
                      config: ShapeConfig | None = None,
                      stature: float | None = None) -> tuple[np.ndarray, list[np.ndarray]]:
    """(shape coefficients (K,), the poses of the frames it used on that body) explaining ``frames``' masks:
    one Levenberg-Marquardt solve over the coefficients and the poses together (the Jacobian's pose part
    is block-diagonal: a frame's residuals depend on the shape and its own pose only), started at
    ``coeffs0`` (clipped to ``max_sigma``) and the frames' poses. stature: metres the body's stature is
    held to (``STATURE_WEIGHT`` x the difference), e.g. an upright person's hull height; None: free."""
    cfg = config or ShapeConfig()
    rcfg = replace(refine_config or RefineConfig(), part_weight=cfg.part_weight, tolerance=cfg.tolerance)
    if len(frames) > cfg.max_frames:
        frames = [frames[int(i)] for i in np.linspace(0, len(frames) - 1, cfg.max_frames).round()]
    sigma = np.asarray(prior.sigma, dtype=np.float64)
    lim, nk = cfg.max_sigma, len(sigma)
    u0 = np.zeros(nk) if coeffs0 is None else np.clip(np.asarray(coeffs0, dtype=np.float64) / sigma, -lim, lim)
    n_p = len(frames[0].params)
    refs = [np.ascontiguousarray(np.asarray(f.params, dtype=np.float64)[6:].reshape(-1, 3)) for f in frames]
    ridge = cfg.ridge * np.sqrt(len(frames))
    fit_config = fit_config or FitConfig()
    centres = [np.ascontiguousarray(f.centres, dtype=np.float64) for f in frames]
    mean_fitter = SkeletonFitter(prior, config=fit_config)
    sws = [np.ascontiguousarray(np.sqrt(rcfg.part_weight * mean_fitter._alpha
                                        * np.clip(np.asarray(f.weights, dtype=np.float64),
                                                  fit_config.min_weight, 1.0))) for f in frames]

    def refiner_for(uu) -> Refiner:
        return Refiner(subject_fitter(prior, np.clip(uu, -lim, lim) * sigma, fit_config), rcfg)

    def frame_residuals(refiner: Refiner, i: int, P) -> np.ndarray:
        a, b = refiner.residuals(P, centres[i], sws[i], frames[i].views, refs[i])
        return np.concatenate([a, b], axis=1)

    def split(x):
        return x[:nk], [x[nk + i * n_p: nk + (i + 1) * n_p] for i in range(len(frames))]

    def prior_terms(uu) -> list[np.ndarray]:
        terms = [ridge * uu]
        if stature is not None:
            terms.append(np.array([STATURE_WEIGHT * (prior.stature(np.clip(uu, -lim, lim) * sigma) - stature)]))
        return terms

    def fun(x):
        uu, ps = split(x)
        refiner = refiner_for(uu)
        return np.concatenate([frame_residuals(refiner, i, p[None])[0] for i, p in enumerate(ps)] + prior_terms(uu))

    def jac(x):
        # block structure: a frame's residuals depend on the shape and its own pose only
        uu, ps = split(x)
        refiner = refiner_for(uu)
        blocks = []
        for i, p in enumerate(ps):
            R = frame_residuals(refiner, i, np.vstack([p, p + _FD_STEP * np.eye(n_p)]))
            blocks.append((R[0], ((R[1:] - R[0]) / _FD_STEP).T))
        r0 = np.concatenate([b[0] for b in blocks] + prior_terms(uu))
        J = np.zeros((len(r0), len(x)))
        h = 1e-3
        for k in range(nk):
            refiner_k = refiner_for(uu + h * np.eye(nk)[k])
            J[:, k] = (np.concatenate([frame_residuals(refiner_k, i, p[None])[0] for i, p in enumerate(ps)]
                                      + prior_terms(uu + h * np.eye(nk)[k])) - r0) / h
        row = 0
        for i, (r, Jp) in enumerate(blocks):
            J[row: row + len(r), nk + i * n_p: nk + (i + 1) * n_p] = Jp
            row += len(r)
        return r0, J

    x0 = np.concatenate([u0] + [np.asarray(f.params, dtype=np.float64) for f in frames])
    x, _ = levenberg_marquardt(fun, jac, x0, cfg.iterations)
    u, ps = split(x)
    return np.clip(u, -lim, lim) * sigma, [p.copy() for p in ps]
