"""Generative refinement after the skeleton fit: pose the body so that it explains the silhouettes.

The skeleton fit matches part centres only; nothing checks its answer against the masks it came from,
and where views are few an arm folds into the torso. This stage re-fits the same parameters
(``models.fit.skeleton_fit``: root and the free bones' axis-angles, warm-started from the fit) with two
silhouette terms added to the fit's own cost (part evidence, joint limits, self-intersection, damping to
the fit's pose):

1. inside: points along each body capsule's axis, projected into every view, must lie at least
   ``kappa`` x the projected radius inside the mask (a bilinear sample of the mask's signed Euclidean
   distance transform over the mask's bounding box plus a margin: ``_refine_kernels.signed_distance``,
   scipy's ``distance_transform_edt`` of the mask less that of its complement to the bit);
2. coverage: mask pixels (per view an even sample of the boundary and a random one of the interior)
   must be covered by the projected body: each residual is its distance outside the nearest projected
   capsule.

Why capsules and 2D: the body is a union of tapered capsules on the bones (``CAPSULES``: the fit's limb
and torso radii plus radii measured on the mean body for the head, neck, hands, feet and the torso's
sides), projected as 2D capsules, so a residual costs a few flops and the whole forward-difference
Jacobian is one compiled call (``_refine_kernels.silhouette_residuals``); rasterising the skinned mesh
would cost ~100x more. In 2D rather than on the carved hull because the hull of four views carries
phantom volume that a 3D coverage term would pull limbs into; the masks are the evidence itself. Pixel
residuals are converted to metres at the capsule's depth, so they weigh against the part term like its
own residuals. The proxy is not the mesh, and on a bent body that bounds what the stage can explain:
on the dense test sequence of ``scripts/sequence_demo.py`` (a subject bending to the floor, clean masks,
4 x 320 x 240) the capsules of the true body at the true pose cover the masks to IoU 0.84 (the mean
body's 0.81), and a solve started there, on the true body, ends 18 mm (joints, mean) from the truth on
the silhouettes alone, 31 mm with that sequence's part evidence, where the re-rendered mesh explains the
masks to IoU 0.88 / 0.86 (the true pose itself: 1.0; the true pose through the fit's free bones only:
0.99).

Part evidence keeps the skeleton fit's weight (``RefineConfig.part_weight`` = 1): at 0.3 the body
explains the masks as well but drifts along them (predicted orientation: tiny test 75.3 vs 73.7 mm, val
55.3 vs 54.7; the 640 x 480 bench scene 77.1 vs 75.0); the arms' parts (arm segments, elbows, wrists,
hands) alone at 0.1 free the dense sequence's misread arms (joints 47.1 vs 35.2 mm, right wrist 150 vs 61
mm) but on val's noisy masks the parts are what holds the arms (50.5 / 54.0 vs 50.7 / 54.9 mm).
Before the descent each arm bone tries +-35 / +-70 degree rotations about its parent's lateral and
forward axes and keeps the one of lowest cost (``RefineConfig.alternative_prior``): a fold whose missing
pixels lie nearer the torso's capsule gives the descent nothing to follow (the synthetic folded arm of
the tests stays folded without it). With a previous frame's pose (tracking) the descent also starts from
it (``Refiner.refine``).

Solver: own Levenberg-Marquardt on the normal equations (``levenberg_marquardt``), at most 10
Jacobians, most frames stopping earlier (3 / 6 / 10: bench scene 80.5 / 78.0 / 76.9 mm at about the same
median cost).

Measured: the CMU default's test split (240 frames, GT / predicted orientation, the mean body, no
tracking, 80 + 80 coverage pixels) 67.6 / 79.3 mm after the skeleton fit -> 63.9 / 75.0 refined; the pose bench
scene (``bench.bench_pose``: 4 x 640 x 480, mean body, true orientation, the geodesic forest) 46.6 -> 37.4 mm
at 28 ms per frame on one core (``RefineConfig``'s docstring and ``docs/results.md`` give each setting's
figures).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from time import perf_counter

import numpy as np

from models.body.rotations import matrix_to_rotvec, rotvec_to_matrix
from models.body.skeleton import BONES, mirror_name
from models.fit.lm import levenberg_marquardt
from models.fit.skeleton_fit import (
    _FD_STEP,
    _JOINT_REFS,
    _PART_REFS,
    _PART_W,
    CYLINDERS,
    FREE_BONES,
    FitResult,
    SkeletonFitter,
    _kernels,
    _ref_index,
)

_H, _T = "head", "tail"
#: name -> (end a: (joint, joint, s), end b, radius at a, radius at b). An end is joint_1 + s (joint_2 -
#: joint_1); a radius is metres, or the name of a skeleton-fit cylinder whose radii (``SkeletonPrior.radii``)
#: it takes. Measured on the shipped mean body (the part-labelled vertices' distance to the axis, about
#: the median): head 0.094, neck 0.06, torso 0.127 (wide and shallow: an axis capsule and two side ones).
CAPSULES: dict[str, tuple] = {
    "L_UArm": ((("LeftArm", _H), ("LeftArm", _H), 0.0), (("LeftForeArm", _H), ("LeftForeArm", _H), 0.0), "L_UArm"),
    "L_WArm": ((("LeftForeArm", _H), ("LeftForeArm", _H), 0.0), (("LeftHand", _H), ("LeftHand", _H), 0.0), "L_WArm"),
    "L_ULeg": ((("LeftUpLeg", _H), ("LeftUpLeg", _H), 0.0), (("LeftLeg", _H), ("LeftLeg", _H), 0.0), "L_ULeg"),
    "L_WLeg": ((("LeftLeg", _H), ("LeftLeg", _H), 0.0), (("LeftFoot", _H), ("LeftFoot", _H), 0.0), "L_WLeg"),
    "L_Hand": ((("LeftHand", _H), ("LeftHand", _T), 1.0), (("LeftHand", _H), ("LeftHand", _T), 4.0), 0.035, 0.03),
    "L_Foot": ((("LeftFoot", _H), ("LeftFoot", _H), 0.0), (("LeftToeBase", _H), ("LeftToeBase", _H), 0.0), 0.04, 0.03),
    "L_Side": ((("LeftUpLeg", _H), ("LeftUpLeg", _H), 0.0), (("Neck", _H), ("LeftArm", _H), 0.6), 0.07, 0.07),
    "Torso": ((("Hips", _H), ("Hips", _H), 0.0), (("Neck", _H), ("Neck", _H), 0.0), 0.1, 0.1),
    "Neck": ((("Neck1", _H), ("Neck1", _H), 0.0), (("Head", _H), ("Head", _H), 0.0), 0.055, 0.055),
    "Head": ((("Head", _H), ("Head", _T), 0.25), (("Head", _H), ("Head", _T), 0.39), 0.09, 0.09),
}


def _mirror_end(end):
    (b1, e1), (b2, e2), s = end
    return (mirror_name(b1), e1), (mirror_name(b2), e2), s


CAPSULES.update({"R" + n[1:]: (_mirror_end(a), _mirror_end(b),
                               *(mirror_name(x) if isinstance(x, str) else x for x in r))
                 for n, (a, b, *r) in list(CAPSULES.items()) if n.startswith("L_")})


#: Bones whose alternatives (``Refiner._alternatives``) are tried before the descent, and the angles.
ALTERNATIVE_BONES: tuple[str, ...] = ("LeftArm", "RightArm", "LeftForeArm", "RightForeArm")
ALTERNATIVE_DEG: tuple[float, ...] = (-70.0, -35.0, 35.0, 70.0)
#: Margin of the distance transforms' crop around a mask's bounding box, a fraction of its size.
CROP_MARGIN = 0.25
#: Longest side (pixels) of a distance transform's grid: a bigger crop is subsampled (precision: the step).
MAX_CROP_SIDE = 300


@dataclass(frozen=True)
class RefineConfig:
    """Weights (all residuals are metres) and budget of the refinement.

    part_weight: the part-evidence term's weight relative to the skeleton fit's; inside / coverage: the
    silhouette terms'; kappa: how much of a capsule's projected radius must lie inside the mask;
    tolerance: metres a mask pixel may lie outside the capsules for free (the capsules are a proxy: a
    buttock or a heel the proxy lacks must not pull a correct pose, a limb 10 cm away must);
    n_boundary / n_interior: coverage pixels per view; iterations: Levenberg-Marquardt steps (Jacobians);
    alternatives: try the arms' alternatives first (``ALTERNATIVE_BONES``), ranked by the silhouette cost
    plus alternative_prior x the rest (part evidence and priors: the part centres of a misread arm hold
    it where the masks say it is not); temporal: weight of the tracking term, temporal x (joints - the
    previous frame's joints) metres, when a previous pose is given.

    Measured (CMU default, first 90 val frames, GT / predicted orientation, refined joints; and the dense
    24-frame test sequence of ``scripts/sequence_demo.py``, a subject bending to the floor with the arms
    reaching down): 80 + 80 coverage pixels and alternatives ranked by the total cost 50.7 / 57.3 mm,
    dense 90.0 mm; 200 + 200 pixels 50.4 / 55.7, dense 81.2; with alternative_prior 0.3 49.8 / 55.9,
    dense 73.7. A coverage weight of 3 (with 200 + 200) reaches 52.6 mm on the clean dense masks but
    65.6 / 68.5 on val's noisy ones, 1.0 gives 55.7 / 57.5: the noise's holes and jitter pull limbs.
    kappa 0.8 / 1.0 (1.0: the whole radius inside, so the shape fit does not swell the body into the
    masks): dense 47.1 / 45.1 mm, re-render IoU 0.817 / 0.836, stature 1.77 / 1.75 m (true 1.745); the
    whole val split (GT / predicted) 50.5 / 54.0 vs 50.8 / 54.8 mm, stature error 39 vs 50 mm.
    """

    part_weight: float = 1.0
    inside: float = 1.0
    coverage: float = 0.5
    kappa: float = 0.8
    tolerance: float = 0.0
    axis_samples: int = 3
    n_boundary: int = 200
    n_interior: int = 200
    iterations: int = 10
    alternatives: bool = True
    damping: float = 1e-3
    temporal: float = 0.3
    alternative_prior: float = 0.3
    seed: int = 0


@functools.cache
def _rk():
    from models._jit import kernels

    return kernels("models.fit._refine_kernels")


def capsule_table(cylinder_radii, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(refs (C, 4) int, s (C, 2), radii (C, 2) metres) of ``CAPSULES`` for the skeleton fit's cylinder radii
    (``SkeletonFitter.radii``: a subject's or the mean's), the radii given in metres times ``scale``
    (``SkeletonFitter.scale``: a short subject's head and torso are smaller too)."""
    cyl = list(CYLINDERS)
    refs, s, radii = [], [], []
    for a, b, *r in CAPSULES.values():
        refs.append([_ref_index(a[0]), _ref_index(a[1]), _ref_index(b[0]), _ref_index(b[1])])
        s.append([a[2], b[2]])
        radii.append(list(cylinder_radii[cyl.index(r[0])]) if isinstance(r[0], str) else [scale * x for x in r])
    return np.array(refs, dtype=np.int64), np.array(s, dtype=np.float64), np.array(radii, dtype=np.float64)


@dataclass
class Views:
    """Per-frame silhouette evidence: signed distance images and coverage pixels, padded to one shape."""

    Ks: np.ndarray
    Rs: np.ndarray
    ts: np.ndarray
    dists: np.ndarray
    sd: np.ndarray          # (V, H, W) float64 pixels, > 0 inside the mask, over each view's crop
    offsets: np.ndarray     # (V, 2) image column, row of the crop's pixel (0, 0)
    steps: np.ndarray       # (V,) image pixels per crop pixel
    sizes: np.ndarray       # (V, 2) the crop's width, height
    image: np.ndarray       # (V, 2) the image's width, height
    pix: np.ndarray         # (V, M, 2) (u, v) coverage pixels
    n_pix: np.ndarray       # (V,)


def signed_distance(mask) -> np.ndarray:
    """(H, W) float64 pixels: each mask pixel's distance to the nearest background pixel, minus each
    background pixel's distance to the nearest mask pixel: ``scipy.ndimage.distance_transform_edt`` of the
    mask less that of its complement, to the bit, compiled (``_refine_kernels.signed_distance``)."""
    return _rk().signed_distance(np.ascontiguousarray(mask, dtype=bool))


def prepare_views(masks, cameras, config: RefineConfig | None = None) -> Views:
    """Signed distance transforms and coverage pixels of (H, W) bool masks seen by ``cameras``.

    Each transform covers the mask's bounding box plus ``CROP_MARGIN`` of its size (beyond it the kernel
    extrapolates by the distance to the crop), every k-th pixel so that the crop's longer side is at most
    ``MAX_CROP_SIDE``: its cost is bounded whatever the image size (a standing person at 4 x 640 x 480:
    every 2nd pixel, 12 -> 3 ms CPU; the bench scene's joints 75.0 -> 78.0 mm, within its frame-to-frame
    spread). A view with an empty mask is left out (it says nothing about where the body is, and would
    pull it towards its corner); projected points beyond a view's image are not asked to be inside."""
    cfg = config or RefineConfig()
    rng = np.random.default_rng(cfg.seed)
    masks = [np.asarray(m, dtype=bool) for m in masks]
    keep = [v for v, m in enumerate(masks) if m.any()]
    masks, cameras = [masks[v] for v in keep], [cameras[v] for v in keep]
    crops, offsets, steps = [], [], []
    for m in masks:
        rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
        if len(rows) == 0:
            crops.append(m[:2, :2])
            offsets.append((0, 0))
            steps.append(1)
            continue
        mr = int(CROP_MARGIN * (rows[-1] - rows[0] + 1)) + 2
        mc = int(CROP_MARGIN * (cols[-1] - cols[0] + 1)) + 2
        r0, c0 = max(rows[0] - mr, 0), max(cols[0] - mc, 0)
        crop = np.zeros((rows[-1] - rows[0] + 1 + 2 * mr, cols[-1] - cols[0] + 1 + 2 * mc), dtype=bool)
        part = m[r0: rows[-1] + 1 + mr, c0: cols[-1] + 1 + mc]     # padded with background beyond the image
        crop[: part.shape[0], : part.shape[1]] = part
        k = max(1, -(-max(crop.shape) // MAX_CROP_SIDE))             # every k-th pixel, centred in its block
        crops.append(crop[k // 2:: k, k // 2:: k])
        offsets.append((c0 + k // 2, r0 + k // 2))
        steps.append(k)
    V = len(crops)
    H = max(c.shape[0] for c in crops)
    W = max(c.shape[1] for c in crops)
    sd = np.full((V, H, W), -1.0)
    M = cfg.n_boundary + cfg.n_interior
    pix = np.zeros((V, M, 2))
    n_pix = np.zeros(V, dtype=np.int64)
    for v, m in enumerate(crops):
        h, w = m.shape
        signed = signed_distance(m)
        inside = np.maximum(signed, 0.0)
        sd[v, :h, :w] = steps[v] * signed                                    # full-resolution pixels
        bd = np.argwhere(m & (inside < 1.5))
        it = np.argwhere(inside >= 1.5)
        pick = [bd[np.linspace(0, len(bd) - 1, min(cfg.n_boundary, len(bd))).astype(np.int64)] if len(bd) else bd,
                it[rng.choice(len(it), min(cfg.n_interior, len(it)), replace=False)] if len(it) else it]
        rc = np.concatenate(pick).astype(np.float64)
        n_pix[v] = len(rc)
        pix[v, : len(rc)] = steps[v] * rc[:, ::-1] + np.asarray(offsets[v], dtype=np.float64)
    return Views(np.array([c.K for c in cameras], dtype=np.float64), np.array([c.R for c in cameras], dtype=np.float64),
                 np.array([c.t for c in cameras], dtype=np.float64),
                 np.array([c.dist for c in cameras], dtype=np.float64), sd, np.array(offsets, dtype=np.float64),
                 np.array(steps, dtype=np.float64), np.array([[c.shape[1], c.shape[0]] for c in crops], dtype=np.int64),
                 np.array([[m.shape[1], m.shape[0]] for m in masks], dtype=np.float64).reshape(-1, 2), pix, n_pix)


class Refiner:
    """Refines a :class:`FitResult` of a :class:`SkeletonFitter` against a frame's masks."""

    def __init__(self, fitter: SkeletonFitter, config: RefineConfig | None = None):
        self.fitter = fitter
        self.config = config or RefineConfig()
        self.caps = capsule_table(fitter.radii, fitter.scale)
        self._t = np.linspace(0.0, 1.0, self.config.axis_samples)

    def _silhouette(self, stack, views: Views) -> np.ndarray:
        cfg = self.config
        refs, s, r = self.caps
        return _rk().silhouette_residuals(stack, refs, s, r, self._t, views.Ks, views.Rs, views.ts, views.dists,
                                          views.sd, views.offsets, views.steps, views.sizes, views.image, views.pix,
                                          views.n_pix,
                                          float(cfg.kappa), float(cfg.inside), float(cfg.coverage),
                                          float(cfg.tolerance), len(stack) > 1)

    def residuals(self, params, centres, sw, views: Views, ref) -> tuple[np.ndarray, np.ndarray]:
        """(prior and part residuals (B, n), silhouette residuals (B, m)) for params (B, N_PARAMS)."""
        f, cfg = self.fitter, self.fitter.config
        P = np.ascontiguousarray(np.atleast_2d(params), dtype=np.float64)
        _, stack, _ = f.pose(P)
        prior = _kernels().fit_residuals(P, stack, _PART_REFS, _PART_W, centres, sw, f._cyl_refs, f._pair_idx,
                                         f.radii, f._lim_frames, f._lim_limits, ref, np.sqrt(cfg.alpha3),
                                         np.sqrt(cfg.alpha4), np.sqrt(self.config.damping), True, True)
        return prior, self._silhouette(stack, views)

    def _alternatives(self, x, centres, sw, views: Views, ref) -> np.ndarray:
        """For each bone of ``ALTERNATIVE_BONES`` in turn, the best by total cost of its current rotation and
        the rotations ``ALTERNATIVE_DEG`` about its parent's lateral and forward axes (an arm folded against
        the torso vs stretched, an elbow bent forward vs back): the descent alone cannot leave a fold whose
        missing pixels lie nearer another capsule. One batched residual call per bone."""
        x = x.copy()
        angles = np.radians(np.asarray(ALTERNATIVE_DEG, dtype=np.float64))
        deltas = np.concatenate([angles[:, None] * np.eye(3)[a] for a in (0, 1)])        # (2 A, 3) parent frame
        Rd = rotvec_to_matrix(deltas)
        for bone in ALTERNATIVE_BONES:
            k = FREE_BONES.index(bone)
            R0 = rotvec_to_matrix(x[6 + 3 * k: 9 + 3 * k])
            X = np.repeat(x[None], len(deltas) + 1, axis=0)
            X[1:, 6 + 3 * k: 9 + 3 * k] = matrix_to_rotvec(Rd @ R0)
            a, b = self.residuals(X, centres, sw, views, ref)
            cost = self.config.alternative_prior * (a * a).sum(axis=1) + (b * b).sum(axis=1)
            x = X[int(np.argmin(cost))]
        return x

    def silhouette_cost(self, params, views: Views) -> float:
        """Half the sum of squared silhouette residuals of one pose (N_PARAMS,)."""
        _, stack, _ = self.fitter.pose(np.atleast_2d(params))
        r = self._silhouette(stack, views)[0]
        return 0.5 * float(r @ r)

    def refine(self, fit: FitResult, centres, weights, views: Views, previous=None) -> FitResult:
        """The pose that explains the masks, from the skeleton fit ``fit`` (its params as the start).

        previous: the previous frame's refined params (tracking). The frame's own estimate is solved (its
        alternatives, its descent: :meth:`solve`), then the track (:meth:`track`), from them and with the
        temporal term (the previous frame's joints as a weak target); the track wins only if its cost,
        temporal term included, is the lower: a lost track explains the masks worse, the frame's estimate
        re-initialises it, and a lost track never pulls the frame's own solve. Both always run: keeping a
        track whose cost is below the frame's unrefined estimate's without the second solve halves the
        cost but gave 52.5 / 53.0 mm instead of 51.0 / 50.6 (first 90 CMU default val frames, GT /
        predicted)."""
        t0 = perf_counter()
        p, cost = self.solve(fit, centres, weights, views)
        if previous is not None:
            p, cost = self.track(fit, centres, weights, views, previous, p, cost)
        return self.result(fit, p, cost, fit.seconds + perf_counter() - t0)

    def _problem(self, fit: FitResult, centres, weights):
        """(centres, part residual weights, the fit's rotations the damping pulls to) as the kernels take them."""
        f = self.fitter
        c = np.ascontiguousarray(centres, dtype=np.float64)
        w = np.clip(np.asarray(weights, dtype=np.float64), f.config.min_weight, 1.0)
        sw = np.ascontiguousarray(np.sqrt(self.config.part_weight * f._alpha * w))
        ref = np.ascontiguousarray(fit.params[6:].reshape(-1, 3))
        return c, sw, ref

    def _solver(self, c, sw, ref, views: Views, target):
        """(fun, jac) of the residuals, with the temporal term toward ``target`` joints unless None."""
        f = self.fitter
        wt = float(self.config.temporal)

        def stacked(X):
            a, b = self.residuals(X, c, sw, views, ref)
            r = np.concatenate([a, b], axis=1)
            if target is None:
                return r
            _, stack, _ = f.pose(X)
            return np.concatenate([r, (wt * (stack[:, _JOINT_REFS] - target)).reshape(len(X), -1)], axis=1)

        def jac(x):
            r = stacked(np.vstack([x, x + _FD_STEP * np.eye(len(x))]))
            return r[0], ((r[1:] - r[0]) / _FD_STEP).T

        return (lambda x: stacked(x[None])[0]), jac

    def solve(self, fit: FitResult, centres, weights, views: Views) -> tuple[np.ndarray, float]:
        """(params, cost): the frame's own solve, from ``fit``'s params (and the alternatives)."""
        c, sw, ref = self._problem(fit, centres, weights)
        x0 = np.asarray(fit.params, dtype=np.float64)
        fun, jac = self._solver(c, sw, ref, views, None)
        start = self._alternatives(x0, c, sw, views, ref) if self.config.alternatives else x0
        return levenberg_marquardt(fun, jac, start, self.config.iterations)

    def track(self, fit: FitResult, centres, weights, views: Views, previous, p, cost) -> tuple[np.ndarray, float]:
        """(params, cost): the solve from the previous frame's refined params ``previous`` with the temporal
        term, if its cost is below ``cost`` (the frame's own solve's, ``p``), else (p, cost). It depends on
        the frame before, so a sequence posed in several processes runs it in one (``models.pose.sequence``)."""
        c, sw, ref = self._problem(fit, centres, weights)
        prev = np.asarray(previous, dtype=np.float64)
        fun, jac = self._solver(c, sw, ref, views, self.fitter.pose(np.atleast_2d(prev))[1][0, _JOINT_REFS])
        p_track, cost_track = levenberg_marquardt(fun, jac, prev, self.config.iterations)
        return (p_track, cost_track) if cost_track < cost else (p, cost)

    def result(self, fit: FitResult, p, cost: float, seconds: float) -> FitResult:
        """The FitResult of refined params ``p`` (its cost appended to ``fit``'s stage costs)."""
        G, stack, rot = self.fitter.pose(p)
        heads, tails = stack[0, : len(BONES)], stack[0, len(BONES):]
        return FitResult(rot[0], p[:3].copy(), heads, tails, stack[0, _JOINT_REFS], p,
                         [*fit.stage_costs, cost], seconds)

    def render(self, params, camera) -> np.ndarray:
        """(height, width) bool: the capsule body at params (N_PARAMS,) projected into ``camera``."""
        _, stack, _ = self.fitter.pose(np.atleast_2d(params))
        refs, s, r = self.caps
        return _rk().render_capsules(stack[0], refs, s, r, np.asarray(camera.K, dtype=np.float64),
                                     np.asarray(camera.R, dtype=np.float64), np.asarray(camera.t, dtype=np.float64),
                                     np.asarray(camera.dist, dtype=np.float64), int(camera.width), int(camera.height))

