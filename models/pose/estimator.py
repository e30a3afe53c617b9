"""3D pose from multi-view silhouettes: the runtime pipeline of the paper, end to end.

carve -> cylindrical descriptor -> orientation (RVM) -> root = hull centroid + learnt offset ->
shape context in the human frame -> part probabilities -> weighted mean-shift -> skeleton fit.

Only numpy / scipy / scikit-learn / joblib are imported (no bpy, pyrender, ``datagen`` or ``training``),
so downstream inference can ``import models.pose.estimator`` anywhere.

What is learnt besides the two trained models travels in a third artifact, ``pose_runtime`` (a plain
dict: root offset in the human frame, per-part mean-shift bandwidths and probability thresholds
(``models.fit.meanshift.fit_min_prob``), per-part centre offsets, voxel size, carve bounds, subject-skeleton
frame count), written by ``training.pose_eval.calibrate``; without it the defaults are zero offsets,
Shotton's 0.065 m bandwidth, no threshold, and the dataset's 15 mm voxels. A stored runtime from before
the thresholds existed has none (its bandwidths were chosen without them).

Why per-part centre offsets: a part's voxel mode is not the point eq. 3 matches it to — the mode of a
torso quadrant sits inside the chest, not at the midpoint of neck and shoulder. The mean difference,
expressed in the human (yaw) frame, is learnt on training frames and added back before the fit.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from time import perf_counter

import numpy as np

from models.body.parts import N_PARTS
from models.body.rotations import yaw_matrix
from models.descriptors.shape_context import DescriptorConfig, cylindrical_descriptor, sample_voxels, shape_context
from models.fit.meanshift import DEFAULT_BANDWIDTH, mean_shift
from models.fit.skeleton_fit import (
    FitConfig,
    FitResult,
    SkeletonFitter,
    SkeletonPrior,
    fit_subject_skeleton,
    joint_estimates,
)
from models.hull.carve import carve
from models.hull.voxels import VoxelGrid

RUNTIME_ARTIFACT = "pose_runtime"
STAGES = ("carve", "descriptors", "orientation", "classification", "mean_shift", "fit")


def euler_to_matrix(angles) -> np.ndarray:
    """(3,) extrinsic xyz Euler radians (the dataset convention) -> (3, 3) body -> world rotation."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", np.asarray(angles, dtype=np.float64)).as_matrix()


def default_runtime() -> dict:
    return {"root_offset": [0.0, 0.0, 0.0], "bandwidths": [DEFAULT_BANDWIDTH] * N_PARTS,
            "part_offsets": [[0.0, 0.0, 0.0]] * N_PARTS,
            "voxel_size": 0.015, "bounds": None, "subject_frames": 10}


def check_runtime(rt, where: str = "runtime settings") -> None:
    """ValueError naming the field unless ``rt`` (a ``pose_runtime`` dict) holds what the pipeline reads:
    a NaN bandwidth or a 1e-9 m voxel would otherwise surface deep inside carving or mean-shift."""
    if not isinstance(rt, dict):
        raise ValueError(f"{where}: expected a dict of runtime settings, got {type(rt).__name__}")

    def arr(key, shape, lo=-np.inf, hi=np.inf):
        try:
            a = np.asarray(rt[key], dtype=np.float64)
        except (TypeError, ValueError, OverflowError):
            a = None
        if a is None or a.shape != shape or not (np.isfinite(a) & (a >= lo) & (a <= hi)).all():
            raise ValueError(f"{where}: field {key!r}: expected {shape or 'a number'} finite in [{lo:g}, {hi:g}], "
                             f"got {str(rt[key])[:80]}")
        return a

    arr("root_offset", (3,), -2.0, 2.0)
    arr("bandwidths", (N_PARTS,), 1e-4, 10.0)
    arr("part_offsets", (N_PARTS, 3), -2.0, 2.0)
    arr("voxel_size", (), 0.002, 0.2)
    if rt.get("bounds") is not None:
        b = arr("bounds", (2, 3), -1000.0, 1000.0)
        if not (b[0] < b[1]).all():
            raise ValueError(f"{where}: field 'bounds': expected [[x0, y0, z0], [x1, y1, z1]] with x0 < x1 etc.")
    n = rt["subject_frames"]
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or not 1 <= n <= 10**6:
        raise ValueError(f"{where}: field 'subject_frames': expected an integer in [1, 1000000], got {n!r}")
    if "yaw_continuity" in rt:
        arr("yaw_continuity", (), 0.0)
    if "min_prob" in rt:
        arr("min_prob", (N_PARTS,), 0.0, 1.0)


@dataclass
class PoseResult:
    """One frame's estimate.

    hull: the carved VoxelGrid. sample_index: (S,) indices into the hull's voxels of the sampled voxels;
    probabilities: (S, 31) part probabilities of those sampled voxels only (the classifier sees shape
    contexts of the S samples, not of all hull voxels). orientation: (3,) radians, extrinsic xyz Euler
    (predicted, or the one given). root: (3,) metres. part_centres (31, 3) metres and
    part_confidence (31,) from mean-shift. joints_before: (17, 3) metres, H3.6M order, from the part
    centres alone; joints: (17, 3) after the skeleton fit. timings: seconds per stage (``STAGES``).
    """

    hull: VoxelGrid
    sample_index: np.ndarray
    probabilities: np.ndarray
    orientation: np.ndarray
    root: np.ndarray
    part_centres: np.ndarray
    part_confidence: np.ndarray
    joints_before: np.ndarray
    joints: np.ndarray
    fit: FitResult | None = None
    timings: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON-ready summary (metres, radians, seconds)."""
        from models.body.skeleton import H36M_NAMES

        return {
            "joint_names": list(H36M_NAMES),
            "joints_before_fit": np.round(self.joints_before, 5).tolist(),
            "joints_after_fit": np.round(self.joints, 5).tolist(),
            "orientation_xyz_euler_rad": np.round(self.orientation, 5).tolist(),
            "root": np.round(self.root, 5).tolist(),
            "part_centres": np.round(self.part_centres, 5).tolist(),
            "part_confidence": np.round(self.part_confidence, 6).tolist(),
            "n_voxels": len(self.hull),
            "timings_s": {k: round(float(v), 6) for k, v in self.timings.items()},
            "units": "metres, radians, seconds; world frame Z up",
        }


class PoseEstimator:
    """Silhouettes + cameras -> 3D pose, with the trained orientation regressor and part classifier.

    Sequences: the first ``subject_frames`` calls fit the body model's mean skeleton and collect their
    joint estimates; after that the subject's skeleton (``fit_subject_skeleton``) is used. Call
    :meth:`reset` between subjects; pass ``subject_coeffs`` to fix the skeleton from the start.

    warm_start: in a sequence, start mean-shift from the previous frame's modes and the skeleton fit
    from its parameters (skipping the root-only stage and the closed-form limb aim); off by default, so
    every frame is estimated on its own. reference: run the numpy reference paths of the carve, the
    shape context, mean-shift and the fit (numpy kinematics, scipy's solver) (same results; kept for the
    benchmark's comparison).
    """

    def __init__(self, orientation_model, part_model, prior: SkeletonPrior, runtime: dict | None = None,
                 fit_config: FitConfig | None = None, subject_coeffs=None, seed: int = 0, cards=None,
                 warm_start: bool = False, reference: bool = False):
        self.warm_start = warm_start
        self.reference = reference
        self.orientation_model = orientation_model
        self.part_model = part_model
        self.prior = prior
        if runtime is not None and not isinstance(runtime, dict):
            raise ValueError(f"runtime settings: expected a dict, got {type(runtime).__name__}")
        self.runtime = dict(default_runtime(), **(runtime or {}))
        check_runtime(self.runtime)
        self.fit_config = fit_config or FitConfig()
        cfg = getattr(part_model, "descriptor_config", None)
        self.descriptor_config = (cfg if isinstance(cfg, DescriptorConfig)
                                  else DescriptorConfig.from_dict(cfg) if cfg else DescriptorConfig())
        self.seed = seed
        self.cards = cards or {}
        self._fixed_coeffs = subject_coeffs
        self.reset()

    @classmethod
    def load(cls, orientation: str = "orientation_rvm", parts: str = "parts_rf", body=None,
             artifacts_root=None, runtime: str | dict | None = RUNTIME_ARTIFACT, **kwargs) -> PoseEstimator:
        """Load the models from the artifact store (sha256-verified) and the body model.

        body: a BodyModel, a path to one, or None (the latest ``body_pca`` under ``artifacts_root``).
        runtime: artifact name of the calibrated runtime settings, a dict, or None for the defaults;
        a missing ``pose_runtime`` artifact falls back to the defaults.
        """
        from models.body.model import BodyModel, find_body_model, load_body_model
        from models.store import artifacts

        orient, ocard = artifacts.load(orientation, root=artifacts_root)
        part, pcard = artifacts.load(parts, root=artifacts_root)
        if not isinstance(body, BodyModel):
            if body is None:
                try:
                    body = find_body_model(artifacts.resolve_root(artifacts_root))
                except FileNotFoundError:
                    body = find_body_model()       # the default artifacts root
            body = load_body_model(body)
        rt = None
        if isinstance(runtime, dict):
            rt = runtime
        elif runtime:
            try:
                rt, rcard = artifacts.load(runtime, root=artifacts_root)
            except artifacts.ArtifactNotFoundError:
                rt = None
            else:
                check_runtime(rt, f"artifact {runtime} {rcard.get('version')}")
                used = (rcard.get("extra") or {}).get("models") or {}
                now = {"orientation": [ocard.get("name"), ocard.get("version")],
                       "parts": [pcard.get("name"), pcard.get("version")]}
                if used and {k: list(v) for k, v in used.items()} != now:
                    import warnings

                    warnings.warn(f"{runtime} {rcard.get('version')} was calibrated with {used}, loading {now}; "
                                  "re-run 'hullforge evaluate' to recalibrate", stacklevel=2)
        return cls(orient, part, SkeletonPrior.from_body(body), runtime=rt,
                   cards={"orientation": ocard, "parts": pcard}, **kwargs)

    def reset(self) -> None:
        """Forget the subject: start a new sequence."""
        self._rng = np.random.default_rng(self.seed)
        self._collected: list[np.ndarray] = []
        self.subject_coeffs = self._fixed_coeffs
        self._previous = None  # (mean-shift modes, fit params) of the last frame, for warm starts
        self._fitter_of_previous = None
        self._fitter = SkeletonFitter(self.prior, *self.prior.skeleton(self.subject_coeffs), self.fit_config,
                                      reference=self.reference)

    def set_subject(self, coeffs) -> None:
        """Use this subject skeleton from now on (e.g. a resumed sequence); None: collect frames again."""
        self._collected = []
        self.subject_coeffs = None if coeffs is None else np.asarray(coeffs, dtype=np.float64)
        self._fitter = SkeletonFitter(self.prior, *self.prior.skeleton(self.subject_coeffs), self.fit_config,
                                      reference=self.reference)

    def _update_subject(self, joints_before: np.ndarray) -> None:
        if self._fixed_coeffs is not None or self.subject_coeffs is not None:
            return
        self._collected.append(joints_before)
        if len(self._collected) >= int(self.runtime["subject_frames"]):
            self.subject_coeffs = fit_subject_skeleton(self.prior, np.stack(self._collected))
            self._fitter = SkeletonFitter(self.prior, *self.prior.skeleton(self.subject_coeffs), self.fit_config,
                                          reference=self.reference)

    def carve(self, silhouettes, cameras) -> VoxelGrid:
        bounds = self.runtime.get("bounds")
        if bounds is not None:
            bounds = tuple(np.asarray(b, dtype=np.float64) for b in bounds)
        return carve([np.asarray(s, dtype=bool) for s in silhouettes], cameras, bounds=bounds,
                     leaf_size=float(self.runtime["voxel_size"]), reference=self.reference)

    def estimate(self, silhouettes, cameras, orientation=None) -> PoseResult:
        """silhouettes: list of (H, W) bool, one per camera, same order as ``cameras``."""
        t0 = perf_counter()
        hull = self.carve(silhouettes, cameras)
        if len(hull) < 2:
            raise ValueError(f"the visual hull has {len(hull)} voxels: are the silhouettes empty or the cameras "
                             "not matching them?")
        return self.estimate_hull(hull, orientation=orientation, timings={"carve": perf_counter() - t0})

    def estimate_hull(self, hull: VoxelGrid, orientation=None, timings: dict | None = None,
                      sample_index=None) -> PoseResult:
        """From a hull onward. orientation: (3,) radians to use instead of the regressor (e.g. ground
        truth, the paper's "GT orientation" rows); sample_index: voxels to describe (default: drawn)."""
        t = dict(timings or {})
        t.setdefault("carve", 0.0)
        pts = hull.centres()
        cfg = self.descriptor_config

        t0 = perf_counter()
        cyl = cylindrical_descriptor(pts, cfg)
        t["descriptors"] = perf_counter() - t0

        t0 = perf_counter()
        if orientation is None:
            angles = self._regress(cyl)
        else:
            angles = np.asarray(orientation, dtype=np.float64)
        t["orientation"] = perf_counter() - t0
        yaw = float(angles[2])
        Rz = yaw_matrix(yaw)
        root = pts.mean(axis=0) + Rz @ np.asarray(self.runtime["root_offset"], dtype=np.float64)

        t0 = perf_counter()
        idx = (sample_voxels(len(pts), cfg.n_samples, self._rng) if sample_index is None
               else np.asarray(sample_index))
        if orientation is None and self.runtime.get("yaw_hypotheses"):
            from models.pose.yaw_hypotheses import resolve_yaw  # front/back flips of a near-symmetric hull

            angles, yaw, Rz, root = resolve_yaw(self, pts, idx, angles)
        sc = shape_context(pts, idx, root, yaw, config=cfg, reference=self.reference)
        t["descriptors"] += perf_counter() - t0

        t0 = perf_counter()
        proba = np.asarray(self.part_model.predict_proba(sc), dtype=np.float64)
        t["classification"] = perf_counter() - t0

        return self._from_probabilities(hull, pts, idx, proba, angles, root, t)

    def predicted_orientation(self, points) -> np.ndarray:
        """(3,) radians: the regressor's root angles for a hull's (N, 3) points, as ``estimate_hull`` predicts
        them (for first passes over a sequence, hypotheses, ...)."""
        return self._regress(cylindrical_descriptor(points, self.descriptor_config))

    def _regress(self, cyl) -> np.ndarray:
        return np.asarray(self.orientation_model.predict(cyl[None]), dtype=np.float64)[0]

    def _from_probabilities(self, hull, pts, idx, proba, angles, root, t) -> PoseResult:
        """Mean-shift and the skeleton fit (with the warm start, when on)."""
        Rz = yaw_matrix(float(angles[2]))
        warm = self._previous if self.warm_start else None
        fitter = self._fitter
        t0 = perf_counter()
        modes, conf = mean_shift(pts[idx], proba, np.asarray(self.runtime["bandwidths"], dtype=np.float64),
                                 min_prob=np.asarray(self.runtime.get("min_prob", 0.0), dtype=np.float64),
                                 start=None if warm is None else warm[0], reference=self.reference)
        centres = modes + np.asarray(self.runtime["part_offsets"], dtype=np.float64) @ Rz.T
        before = joint_estimates(centres)
        t["mean_shift"] = perf_counter() - t0

        t0 = perf_counter()
        weights = conf / max(np.median(conf), 1e-12)
        fit = fitter.fit(centres, weights=weights, orientation=euler_to_matrix(angles),
                         init=None if warm is None or fitter is not self._fitter_of_previous else warm[1], hull=hull)
        self._update_subject(before)
        self._previous, self._fitter_of_previous = (modes, fit.params), fitter
        t["fit"] = perf_counter() - t0
        t["total"] = sum(t[k] for k in STAGES)
        return PoseResult(hull, idx, proba, angles, root, centres, conf, before, fit.joints, fit, t)
