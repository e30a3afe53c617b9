"""3D pose from multi-view silhouettes: the runtime pipeline of the paper, end to end.

carve -> cylindrical descriptor -> orientation (RVM) -> root = hull centroid + learnt offset ->
shape context in the human frame -> part probabilities -> weighted mean-shift -> skeleton fit ->
silhouette refinement (``models.fit.refine``; where the masks are given, on unless ``PoseSettings.refine``
is false: on the tiny dataset it lowers the joint error and raises the masks' coverage on val and test,
with both orientations).

Only numpy / scipy / scikit-learn / joblib are imported (no bpy, pyrender, ``datagen`` or ``training``),
so downstream inference can ``import models.pose.estimator`` anywhere.

What is learnt besides the two trained models is :class:`PoseSettings`, stored as a third artifact,
``pose_runtime`` (a plain dict, so loading it runs no code: root offset in the human frame, per-part
mean-shift bandwidths and probability thresholds (``models.fit.meanshift.fit_min_prob``), per-part centre
offsets, voxel size, carve bounds, subject-skeleton frame count), written by ``hullforge evaluate
--save-runtime``; without it the defaults are zero offsets, Shotton's 0.065 m bandwidth, no threshold, and
the dataset's 15 mm voxels. A stored runtime without thresholds has its bandwidths chosen without them.

Why per-part centre offsets: a part's voxel mode is not the point eq. 3 matches it to — the mode of a
torso quadrant sits inside the chest, not at the midpoint of neck and shoulder. The mean difference,
expressed in the human (yaw) frame, is learnt on training frames and added back before the fit.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from time import perf_counter
from typing import Any

import numpy as np

from models.body.parts import N_PARTS
from models.body.rotations import euler_xyz_to_matrix, yaw_matrix
from models.descriptors.shape_context import DescriptorConfig, cylindrical_descriptor, sample_voxels, shape_context
from models.descriptors.voxel_features import part_inputs_for
from models.errors import HullforgeError
from models.estimators.predictors import frame_probabilities
from models.fit.meanshift import DEFAULT_BANDWIDTH, mean_shift
from models.fit.skeleton_fit import (
    FitConfig,
    FitResult,
    SkeletonFitter,
    SkeletonPrior,
    fit_subject_skeleton,
    joint_estimates,
)
from models.hull.camera import Camera
from models.hull.carve import carve
from models.hull.silhouettes import MaskError
from models.hull.voxels import VoxelGrid
from models.pose import turned as turned_mod

RUNTIME_ARTIFACT = "pose_runtime"
STAGES = ("carve", "descriptors", "orientation", "classification", "mean_shift", "fit", "refine", "shape")


#: (3,) extrinsic xyz Euler radians (the dataset convention) -> (3, 3) body -> world rotation.
euler_to_matrix = euler_xyz_to_matrix


#: A frame's own shape fit is kept only if its stature is at most the hull's height over this: a person
#: standing, walking or stepping is at least ~0.9 of their stature tall. Measured (hullforge evaluate and
#: plausibility): at 0.85 the vendored real capture (a 1.51 m woman in a long dress, hull 1.515 m) keeps
#: a 1.767 m body bent inside the dress (71 % of the joints inside every mask); at 0.88 it is refused and
#: refitted standing, 1.528 m (88 %), while the CMU default's refined joints move 52.5 / 59.2 -> 53.4 /
#: 59.7 mm on test and 50.6 / 53.9 -> 50.9 / 54.1 on val (GT / predicted orientation; stature error 61 ->
#: 67 mm on test): people standing or walking lose a little where a knee bend shortens the hull, clothed
#: people gain much more.
UPRIGHT_RATIO = 0.88


#: An estimate whose torso (pelvis -> neck) is within this many degrees of vertical stands upright.
UPRIGHT_TORSO_DEG = 25.0


def _upright(joints: np.ndarray) -> bool:
    """Is the torso of (17, 3) H3.6M joints (pelvis 0, neck 9) within ``UPRIGHT_TORSO_DEG`` of vertical?"""
    v = np.asarray(joints[9] - joints[0], dtype=np.float64)
    n = float(np.linalg.norm(v))
    return n > 0 and float(v[2]) / n >= np.cos(np.radians(UPRIGHT_TORSO_DEG))


class SettingsError(HullforgeError):
    """Runtime settings (a ``pose_runtime`` artifact or a dict) that the pipeline cannot use: names the field."""


#: Fields ``to_dict`` writes only when set (None; ``yaw_hypotheses`` when True), so a stored dict without them
#: comes back without them.
#: Whether the silhouette refinement (``models.fit.refine``) runs by default (its docstring has the
#: measurements that chose this); see :class:`PoseSettings`.
REFINE_DEFAULT = True

_OPTIONAL = ("min_prob", "calibration_frames", "calibration_split", "calibration_dataset", "yaw_hypotheses",
             "yaw_continuity", "yaw_offsets_deg", "yaw_refine_deg")
#: Fields ``to_dict`` writes only when they differ from the default (a stored dict without them keeps
#: following the default).
_UNLESS_DEFAULT = ("refine", "refine_iterations", "subject_shape", "track", "turn_hypothesis")


@dataclass(frozen=True)
class PoseSettings:
    """What the pipeline learns besides the two trained models: the ``pose_runtime`` artifact, typed.

    Metres and degrees. root_offset (3,): hull centroid -> root in the human (yaw) frame. bandwidths
    (31,): per-part mean-shift bandwidths. part_offsets (31, 3): voxel mode -> part centre, human frame.
    voxel_size: carve leaf size. bounds: ((x0, y0, z0), (x1, y1, z1)) carve volume, None for the carve's
    default. subject_frames: frames fitted with the mean skeleton before the subject's is estimated.
    min_prob (31,): per-part mean-shift probability thresholds (None: none). yaw_hypotheses: re-choose
    the regressor's yaw among front/back hypotheses by part confidence (``models.pose.yaw_hypotheses``),
    with yaw_continuity (score lost per radian of jump between frames; None: 0), yaw_offsets_deg and
    yaw_refine_deg (None: that module's defaults). refine: after the skeleton fit, re-pose the body so it
    explains the masks (``models.fit.refine``; only where the masks and cameras are given: ``estimate``, or
    ``estimate_hull`` with ``silhouettes``), with at most refine_iterations solver steps. subject_shape: while
    the subject's body is unknown (the warm-up, or a single frame), each refined frame also fits the body
    model's shape coefficients to its masks, together with its pose (``models.fit.subject_shape``), and the
    subject's body is the mean of those frames' coefficients. track: in a sequence (the calls between two
    :meth:`PoseEstimator.reset`), the refinement also starts from the previous frame's refined pose, with a
    temporal term, and keeps the start whose result explains the frame better (``models.fit.refine``:
    the skeleton fit's estimate re-initialises a lost track). turn_hypothesis: where the masks are given
    and the labels unsure, also estimate the hull turned upside down, and keep that estimate where it
    stands on its hands and explains the masks better (``models.pose.turned``). calibration_*: where the
    settings were learnt (information only). extra: keys this version does not read, kept so ``to_dict``
    gives them back.

    Built directly, the values are checked like :meth:`from_dict` (lists become tuples); an invalid value
    raises :class:`SettingsError` naming the field.
    """

    root_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    bandwidths: tuple[float, ...] = (DEFAULT_BANDWIDTH,) * N_PARTS
    part_offsets: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 0.0),) * N_PARTS
    voxel_size: float = 0.015
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    subject_frames: int = 10
    min_prob: tuple[float, ...] | None = None
    calibration_frames: int | None = None
    calibration_split: str | None = None
    calibration_dataset: str | None = None
    yaw_hypotheses: bool = False
    yaw_continuity: float | None = None
    yaw_offsets_deg: tuple[float, ...] | None = None
    yaw_refine_deg: float | None = None
    refine: bool = REFINE_DEFAULT
    refine_iterations: int = 10
    subject_shape: bool = True
    track: bool = True
    turn_hypothesis: bool = True
    extra: Mapping[str, Any] = field(default_factory=dict, hash=False)

    def __post_init__(self) -> None:
        given = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "extra"}
        given = {k: v for k, v in given.items() if v is not None or k == "bounds"}
        for k, v in _coerce(given, "PoseSettings").items():
            object.__setattr__(self, k, v)
        object.__setattr__(self, "extra", dict(self.extra))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "runtime settings") -> PoseSettings:
        """Settings from a ``pose_runtime`` dict; keys it lacks take the defaults. :class:`SettingsError`
        (one line: ``where``, the field, what was expected) on a value the pipeline cannot use -- a NaN
        bandwidth or a 1e-9 m voxel would otherwise surface deep inside carving or mean-shift."""
        if not isinstance(d, Mapping):
            raise SettingsError(f"{where}: expected a dict of runtime settings, got {type(d).__name__}")
        names = {f.name for f in fields(cls)} - {"extra"}
        values = _coerce({k: v for k, v in d.items() if k in names}, where)
        return cls(**values, extra={k: v for k, v in d.items() if k not in names})

    def to_dict(self) -> dict[str, Any]:
        """The ``pose_runtime`` dict (JSON-ready lists); ``from_dict(s.to_dict()) == s``."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if (f.name == "extra" or (f.name in _OPTIONAL and (v is None or v is False))
                    or (f.name in _UNLESS_DEFAULT and v == f.default)):
                continue
            out[f.name] = _as_lists(v)
        out.update(self.extra)
        return out


def _as_lists(v: Any) -> Any:
    return [_as_lists(x) for x in v] if isinstance(v, tuple) else v


def _coerce(rt: dict[str, Any], where: str) -> dict[str, Any]:
    """Checked, typed field values of the keys of ``rt`` (see :meth:`PoseSettings.from_dict`)."""

    def arr(key: str, shape: tuple[int, ...] | None, lo: float = -np.inf, hi: float = np.inf) -> np.ndarray:
        try:
            a = np.asarray(rt[key], dtype=np.float64)
        except (TypeError, ValueError, OverflowError):
            a = None
        ok = a is not None and (a.shape == shape if shape is not None else a.ndim == 1 and a.size > 0)
        if a is None or not ok or not (np.isfinite(a) & (a >= lo) & (a <= hi)).all():
            what = "a non-empty list" if shape is None else shape or "a number"
            raise SettingsError(f"{where}: field {key!r}: expected {what} finite in [{lo:g}, {hi:g}], "
                                f"got {str(rt[key])[:80]}")
        return a

    def integer(key: str, lo: int, hi: int) -> int:
        n = rt[key]
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or not lo <= n <= hi:
            raise SettingsError(f"{where}: field {key!r}: expected an integer in [{lo}, {hi}], got {n!r}")
        return int(n)

    def flat(a: np.ndarray) -> tuple[float, ...]:
        return tuple(float(x) for x in a)

    out: dict[str, Any] = {}
    if "root_offset" in rt:
        out["root_offset"] = flat(arr("root_offset", (3,), -2.0, 2.0))
    if "bandwidths" in rt:
        out["bandwidths"] = flat(arr("bandwidths", (N_PARTS,), 1e-4, 10.0))
    if "part_offsets" in rt:
        out["part_offsets"] = tuple(flat(r) for r in arr("part_offsets", (N_PARTS, 3), -2.0, 2.0))
    if "voxel_size" in rt:
        out["voxel_size"] = float(arr("voxel_size", (), 0.002, 0.2))
    if "bounds" in rt:
        out["bounds"] = None
        if rt["bounds"] is not None:
            b = arr("bounds", (2, 3), -1000.0, 1000.0)
            if not (b[0] < b[1]).all():
                raise SettingsError(f"{where}: field 'bounds': expected [[x0, y0, z0], [x1, y1, z1]] with x0 < x1 "
                                    "etc.")
            out["bounds"] = (flat(b[0]), flat(b[1]))
    if "subject_frames" in rt:
        out["subject_frames"] = integer("subject_frames", 1, 10**6)
    if "min_prob" in rt:
        out["min_prob"] = flat(arr("min_prob", (N_PARTS,), 0.0, 1.0))
    if "calibration_frames" in rt:
        out["calibration_frames"] = integer("calibration_frames", 0, 10**9)
    for key in ("calibration_split", "calibration_dataset"):
        if key in rt:
            if not isinstance(rt[key], str):
                raise SettingsError(f"{where}: field {key!r}: expected a string, got {str(rt[key])[:80]}")
            out[key] = rt[key]
    if "yaw_hypotheses" in rt:
        if not isinstance(rt["yaw_hypotheses"], bool | np.bool_):
            raise SettingsError(f"{where}: field 'yaw_hypotheses': expected true or false, "
                                f"got {str(rt['yaw_hypotheses'])[:80]}")
        out["yaw_hypotheses"] = bool(rt["yaw_hypotheses"])
    if "yaw_continuity" in rt:
        out["yaw_continuity"] = float(arr("yaw_continuity", (), 0.0))
    if "yaw_offsets_deg" in rt:
        out["yaw_offsets_deg"] = flat(arr("yaw_offsets_deg", None, -180.0, 180.0))
    if "yaw_refine_deg" in rt:
        out["yaw_refine_deg"] = float(arr("yaw_refine_deg", (), 0.0, 90.0))
    for name in ("refine", "subject_shape", "track", "turn_hypothesis"):
        if name in rt:
            if not isinstance(rt[name], bool | np.bool_):
                raise SettingsError(f"{where}: field '{name}': expected true or false, got {str(rt[name])[:80]}")
            out[name] = bool(rt[name])
    if "refine_iterations" in rt:
        out["refine_iterations"] = integer("refine_iterations", 1, 1000)
    return out


@dataclass
class PoseResult:
    """One frame's estimate.

    hull: the carved VoxelGrid. sample_index: (S,) indices into the hull's voxels of the sampled voxels;
    probabilities: (S, 31) part probabilities of those sampled voxels only (the classifier sees shape
    contexts of the S samples, not of all hull voxels). orientation: (3,) radians, extrinsic xyz Euler
    (predicted, or the one given). root: (3,) metres. part_centres (31, 3) metres and
    part_confidence (31,) from mean-shift. joints_before: (17, 3) metres, H3.6M order, from the part
    centres alone; joints: (17, 3) the final estimate (after the refinement when it ran, else the skeleton
    fit); fit: its FitResult; joints_fit: (17, 3) the skeleton fit's joints (== joints without the
    refinement); refined: whether the refinement ran (``to_dict``'s ``refinement_cost``: its final
    least-squares cost, half the sum of squared residuals in metres, the masks' and the priors').
    timings: seconds per stage (``STAGES``). body: the body the joints were estimated on
    (``PoseEstimator.subject_body``: stature, bone lengths, source). track_input: (skeleton fit, part
    centres, weights, prepared masks) of a frame not yet completed (``PoseEstimator.deferred``), what
    :meth:`PoseEstimator.complete` needs; None once completed; not part of ``to_dict``. turned: the
    estimate is the upside-down hypothesis's (``models.pose.turned``).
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
    timings: dict[str, float] = field(default_factory=dict)
    joints_fit: np.ndarray | None = None
    refined: bool = False
    body: dict[str, Any] | None = None
    track_input: tuple | None = field(default=None, repr=False)
    turned: bool = False

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (metres, radians, seconds)."""
        from models.body.skeleton import H36M_NAMES

        return {
            "joint_names": list(H36M_NAMES),
            "joints_before_fit": np.round(self.joints_before, 5).tolist(),
            "joints_after_fit": np.round(self.joints, 5).tolist(),
            **({"joints_skeleton_fit": np.round(self.joints_fit, 5).tolist()}
               if self.refined and self.joints_fit is not None else {}),
            "refined": bool(self.refined),
            **({"turned": True} if self.turned else {}),
            **({"refinement_cost": round(float(self.fit.stage_costs[-1]), 8)}
               if self.refined and self.fit is not None and self.fit.stage_costs else {}),
            "orientation_xyz_euler_rad": np.round(self.orientation, 5).tolist(),
            "root": np.round(self.root, 5).tolist(),
            "part_centres": np.round(self.part_centres, 5).tolist(),
            "part_confidence": np.round(self.part_confidence, 6).tolist(),
            "n_voxels": len(self.hull),
            **({"body": self.body} if self.body is not None else {}),
            "timings_s": {k: round(float(v), 6) for k, v in self.timings.items()},
            "units": "metres, radians, seconds; world frame Z up",
        }


class PoseEstimator:
    """Silhouettes + cameras -> 3D pose, with the trained orientation regressor and part classifier.

    Sequences: the first ``settings.subject_frames`` calls fit the body model's mean skeleton and collect
    their joint estimates; after that the subject's skeleton (``fit_subject_skeleton``) is used. Call
    :meth:`reset` between subjects or sequences; pass ``subject_coeffs`` to fix the skeleton from the start.

    runtime: :class:`PoseSettings` (a ``pose_runtime`` dict is converted; its missing keys take the
    defaults). warm_start: in a sequence, start mean-shift from the previous frame's modes and the skeleton
    fit from its parameters (skipping the root-only stage and the closed-form limb aim); off by default, so
    every frame is estimated on its own. reference: run the numpy reference paths of the carve, the
    shape context, mean-shift and the fit (numpy kinematics, scipy's solver) (same results; kept for the
    benchmark's comparison).
    """

    def __init__(self, orientation_model: Any, part_model: Any, prior: SkeletonPrior,
                 runtime: PoseSettings | Mapping[str, Any] | None = None, fit_config: FitConfig | None = None,
                 subject_coeffs: np.ndarray | None = None, seed: int = 0, cards: dict[str, dict] | None = None,
                 warm_start: bool = False, reference: bool = False):
        self.warm_start = warm_start
        self.deferred = False     # estimate_hull stops before :meth:`complete` (a sequence's worker processes)
        self.reference = reference
        self.orientation_model = orientation_model
        self.part_model = part_model
        self.prior = prior
        self.settings: PoseSettings = (runtime if isinstance(runtime, PoseSettings)
                                       else PoseSettings.from_dict({} if runtime is None else runtime))
        self.fit_config = fit_config or FitConfig()
        cfg = getattr(part_model, "descriptor_config", None)
        self.descriptor_config = (cfg if isinstance(cfg, DescriptorConfig)
                                  else DescriptorConfig.from_dict(cfg) if cfg else DescriptorConfig())
        self.seed = seed
        self.cards = cards or {}
        self._fixed_coeffs = subject_coeffs
        self.reset()

    @classmethod
    def load(cls, orientation: str = "orientation_rvm", parts: str = "parts_rf", body: Any = None,
             artifacts_root: str | Path | None = None,
             runtime: str | PoseSettings | Mapping[str, Any] | None = RUNTIME_ARTIFACT,
             **kwargs: Any) -> PoseEstimator:
        """Load the models from the artifact store (sha256-verified) and the body model.

        body: a BodyModel, a path to one, or None (the latest ``body_pca`` under ``artifacts_root``).
        runtime: artifact name of the calibrated settings, a PoseSettings (or dict), or None for the
        defaults; a missing ``pose_runtime`` artifact falls back to the defaults.
        """
        from models.body.model import BodyModel, find_body_model, load_body_model
        from models.estimators.compat import check_pose_models
        from models.store import artifacts

        orient, ocard = artifacts.load(orientation, root=artifacts_root, runtime=True)
        part, pcard = artifacts.load(parts, root=artifacts_root, runtime=True)
        check_pose_models(orient, ocard, part, pcard, root=artifacts_root)
        if not isinstance(body, BodyModel):
            if body is None:
                try:
                    body = find_body_model(artifacts.resolve_root(artifacts_root))
                except FileNotFoundError:
                    body = find_body_model()       # the default artifacts root
            body = load_body_model(body)
        settings: PoseSettings | Mapping[str, Any] | None = None
        if isinstance(runtime, PoseSettings | Mapping):
            settings = runtime
        elif runtime:
            try:
                rt, rcard = artifacts.load(runtime, root=artifacts_root)
            except artifacts.ArtifactNotFoundError:
                settings = None
            else:
                settings = PoseSettings.from_dict(rt, f"artifact {runtime} {rcard.get('version')}")
                used = (rcard.get("extra") or {}).get("models") or {}
                now = {"orientation": [ocard.get("name"), ocard.get("version")],
                       "parts": [pcard.get("name"), pcard.get("version")]}
                if used and {k: list(v) for k, v in used.items()} != now:
                    import warnings

                    warnings.warn(f"{runtime} {rcard.get('version')} was calibrated with {used}, loading {now}; "
                                  "re-run 'hullforge evaluate' to recalibrate", stacklevel=2)
        if hasattr(part, "prepare"):
            part.prepare()                  # the forest's table now, not at the first frame
        return cls(orient, part, SkeletonPrior.from_body(body), runtime=settings,
                   cards={"orientation": ocard, "parts": pcard}, **kwargs)

    def reset(self) -> None:
        """Forget the subject and the last frame: start a new sequence (skeleton, warm start, previous yaw)."""
        self._rng = np.random.default_rng(self.seed)
        self._collected: list[np.ndarray] = []
        self.subject_coeffs = self._fixed_coeffs
        self._previous: tuple[np.ndarray, np.ndarray] | None = None  # (modes, fit params) of the last frame
        self._fitter_of_previous: SkeletonFitter | None = None
        self._previous_yaw: float | None = None   # the yaw hypotheses' continuity term compares with it
        self._refiner: Any = None     # models.fit.refine.Refiner, built on first use (it imports numba kernels)
        self._track: np.ndarray | None = None    # the previous frame's refined params (settings.track)
        self._shape_coeffs: list[np.ndarray] = []   # the warm-up frames' own shape coefficients
        self._bent_coeffs: list[np.ndarray] = []    # those of bent frames, refused by the stature rule
        self.subject_source = "fixed" if self.subject_coeffs is not None else "mean"
        self._fitter = self.fitter_for(self.subject_coeffs)

    def fitter_for(self, coeffs: np.ndarray | None) -> SkeletonFitter:
        """A skeleton fitter on the body of shape ``coeffs`` (None: the mean): its skeleton and radii."""
        from models.fit.subject_shape import subject_fitter

        return subject_fitter(self.prior, coeffs, self.fit_config, reference=self.reference)

    def set_subject(self, coeffs: np.ndarray | None) -> None:
        """Use this subject skeleton from now on (e.g. a resumed sequence); None: collect frames again."""
        self._collected = []
        self._shape_coeffs = []
        self._bent_coeffs = []
        self.subject_coeffs = None if coeffs is None else np.asarray(coeffs, dtype=np.float64)
        self.subject_source = "mean" if coeffs is None else "given"
        self._fitter = self.fitter_for(self.subject_coeffs)

    def set_track(self, params: np.ndarray | None) -> None:
        """Track from these refined params (N_PARAMS,) at the next frame (``settings.track``), e.g. the last
        frame of a resumed run; None: the next frame starts a new track."""
        self._track = None if params is None else np.asarray(params, dtype=np.float64).copy()

    def warm_up_left(self) -> int:
        """Frames still to estimate before the subject's body is (0 when known or fixed)."""
        if self._fixed_coeffs is not None or self.subject_coeffs is not None:
            return 0
        return max(1, self.settings.subject_frames - len(self._collected))

    def _update_subject(self, joints_before: np.ndarray) -> None:
        if self._fixed_coeffs is not None or self.subject_coeffs is not None:
            return
        self._collected.append(joints_before)
        if len(self._collected) >= self.settings.subject_frames:
            self.finish_subject()

    def finish_subject(self) -> np.ndarray | None:
        """Estimate the subject's body now from the frames seen so far (the warm-up does it after
        ``settings.subject_frames``; a short sequence calls this) and use it from the next frame on: the
        mean of the frames' own shape coefficients (``settings.subject_shape``: fitted to each refined
        frame's masks) -- the paper's "project and take the mean"; where every such fit was refused because
        its frame was bent (the hull's height cannot bound a bent person's stature), the mean of those fits
        (the dense 24-frame test sequence, bent to the floor: 1.77 m against a true 1.745 m, where the
        joints give 1.81 m; joints 51.0 -> 47.1 mm); where no frame was refined, the joint-based estimate
        (``fit_subject_skeleton``). None when no frame was seen; a known subject stays."""
        if self.subject_coeffs is not None or not self._collected:
            return self.subject_coeffs
        if self._shape_coeffs:
            coeffs, source = np.mean(self._shape_coeffs, axis=0), "silhouettes"
        elif self._bent_coeffs:
            coeffs, source = np.mean(self._bent_coeffs, axis=0), "silhouettes of bent frames"
        else:
            coeffs, source = fit_subject_skeleton(self.prior, np.stack(self._collected)), "joints"
        self.subject_coeffs = np.asarray(coeffs, dtype=np.float64)
        self.subject_source = source
        self._fitter = self.fitter_for(self.subject_coeffs)
        self._collected, self._shape_coeffs, self._bent_coeffs = [], [], []
        return self.subject_coeffs

    def subject_body(self) -> dict:
        """The body the estimates use: stature, rest bone lengths (metres), shape coefficients and where
        they come from ("mean" during the warm-up, "joints", "silhouettes", "silhouettes of bent frames",
        "given" or "fixed")."""
        return {**self._body_summary(self.subject_coeffs), "source": self.subject_source}

    def carve(self, silhouettes: Sequence[np.ndarray], cameras: Sequence[Camera]) -> VoxelGrid:
        bounds = self.settings.bounds
        return carve([np.asarray(s, dtype=bool) for s in silhouettes], list(cameras),
                     bounds=None if bounds is None else tuple(np.asarray(b, dtype=np.float64) for b in bounds),
                     leaf_size=self.settings.voxel_size, reference=self.reference)

    def estimate(self, silhouettes: Sequence[np.ndarray], cameras: Sequence[Camera],
                 orientation: np.ndarray | None = None) -> PoseResult:
        """silhouettes: (H, W) bool masks, one per camera, in the order of ``cameras``; orientation: (3,)
        radians to use instead of the regressor."""
        t0 = perf_counter()
        hull = self.carve(silhouettes, cameras)
        if len(hull) < 2:
            raise MaskError(f"the visual hull has {len(hull)} voxels: are the silhouettes empty or the cameras "
                            "not matching them?")
        return self.estimate_hull(hull, orientation=orientation, timings={"carve": perf_counter() - t0},
                                  silhouettes=silhouettes, cameras=cameras)

    def estimate_hull(self, hull: VoxelGrid, orientation: np.ndarray | None = None,
                      timings: dict[str, float] | None = None, sample_index: np.ndarray | None = None,
                      silhouettes: Sequence[np.ndarray] | None = None,
                      cameras: Sequence[Camera] | None = None) -> PoseResult:
        """From a hull onward. orientation: (3,) radians to use instead of the regressor (e.g. ground
        truth, the paper's "GT orientation" rows); sample_index: voxels to describe (default: drawn);
        silhouettes / cameras: the masks the hull was carved from, for the refinement
        (``PoseSettings.refine``; without them it does not run)."""
        t = dict(timings or {})
        t.setdefault("carve", 0.0)
        pts = hull.centres()
        t0 = perf_counter()
        idx = (sample_voxels(len(pts), self.descriptor_config.n_samples, self._rng) if sample_index is None
               else np.asarray(sample_index))
        t["descriptors"] = perf_counter() - t0
        angles, root, proba, first = self._labels(hull, pts, idx, orientation, t, hypotheses=True)
        views = (silhouettes, cameras) if silhouettes is not None and cameras is not None else None
        return self._from_probabilities(hull, pts, idx, proba, angles, root, t, views,
                                        given=orientation is not None, first=first)

    def _labels(self, hull: VoxelGrid, pts: np.ndarray, idx: np.ndarray, orientation, t: dict,
                hypotheses: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(angles, root, part probabilities of the sampled voxels ``idx``, the first stage's: see
        ``models.estimators.predictors.frame_probabilities``): the orientation (the one given,
        else the regressor's; with ``hypotheses`` and ``PoseSettings.yaw_hypotheses`` its yaw re-chosen),
        the root and the classifier. Adds each stage's seconds to ``t``."""
        cfg = self.descriptor_config
        t0 = perf_counter()
        cyl = cylindrical_descriptor(pts, cfg) if orientation is None else None
        t["descriptors"] = t.get("descriptors", 0.0) + perf_counter() - t0
        t0 = perf_counter()
        angles = self._regress(cyl) if orientation is None else np.asarray(orientation, dtype=np.float64)
        t["orientation"] = t.get("orientation", 0.0) + perf_counter() - t0
        yaw = float(angles[2])
        root = pts.mean(axis=0) + yaw_matrix(yaw) @ np.asarray(self.settings.root_offset, dtype=np.float64)
        t0 = perf_counter()
        if hypotheses and orientation is None and self.settings.yaw_hypotheses:
            angles, yaw, _, root = self.hypothesis_yaw(pts, idx, angles, hull)   # front/back flips of a symmetric hull
        sc = shape_context(pts, idx, root, yaw, config=cfg, reference=self.reference)
        sc = part_inputs_for(self.part_model, sc, hull, idx)       # + the geodesic features the model takes
        t["descriptors"] += perf_counter() - t0
        t0 = perf_counter()
        proba, first = frame_probabilities(self.part_model, sc, pts[idx])
        t["classification"] = t.get("classification", 0.0) + perf_counter() - t0
        return angles, root, proba, first

    def hypothesis_yaw(self, points: np.ndarray, sample_index: np.ndarray, angles: np.ndarray,
                       hull: VoxelGrid | None = None) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
        """(angles, yaw, Rz, root) with the yaw re-chosen among hypotheses (``models.pose.yaw_hypotheses``);
        the chosen yaw is what the next frame's continuity term compares with, until :meth:`reset`."""
        from models.pose.yaw_hypotheses import resolve_yaw

        angles, yaw, Rz, root = resolve_yaw(self, points, sample_index, angles, previous=self._previous_yaw,
                                            hull=hull)
        self._previous_yaw = yaw
        return angles, yaw, Rz, root

    def predicted_orientation(self, points: np.ndarray) -> np.ndarray:
        """(3,) radians: the regressor's root angles for a hull's (N, 3) points, as ``estimate_hull`` predicts
        them (for first passes over a sequence, hypotheses, ...)."""
        return self._regress(cylindrical_descriptor(points, self.descriptor_config))

    def _regress(self, cyl) -> np.ndarray:
        return np.asarray(self.orientation_model.predict(cyl[None]), dtype=np.float64)[0]

    def _from_probabilities(self, hull, pts, idx, proba, angles, root, t, views=None,
                            given: bool = False, first=None) -> PoseResult:
        """Mean-shift, the skeleton fit (with the warm start, when on) and the refinement (when on and
        ``views`` = (masks, cameras) are given), with the upside-down hypothesis where the labels are unsure
        (``models.pose.turned``; ``given``: the orientation was given, not regressed; ``first``: the first
        stage's probabilities, which say how sure the labels are, default ``proba``)."""
        s = self.settings
        first = proba if first is None else first
        warm = self._previous if self.warm_start else None
        fitter = self._fitter
        modes, conf, centres, before, weights, fit = self._centres_and_fit(hull, pts, idx, proba, angles, t, warm)
        t0 = perf_counter()
        final = fit
        prepared = None
        turned = False
        if s.refine and views is not None:
            from models.fit.refine import prepare_views

            masks, cams = views
            prepared = prepare_views(masks, cams, self._refine_config())     # for the refinement and the shape
            refiner = self._refiner_for(fitter)
            p, cost = refiner.solve(fit, centres, weights, prepared)          # the frame's own solve
            if s.turn_hypothesis and turned_mod.unsure(first) and (not given or turned_mod.upside_down(angles)):
                tt: dict[str, float] = {}        # the turned pass's own stages, counted there, not in refine
                alt = self._turned(hull, idx, first, angles if given else None, refiner, prepared, p, tt)
                for k, v in tt.items():
                    t[k] = t.get(k, 0.0) + v
                    t0 += v
                if alt is not None:
                    proba, angles, root, modes, conf, centres, before, weights, fit, p, cost = alt
                    turned = True
            final = refiner.result(fit, p, cost, fit.seconds + perf_counter() - t0)
        self._previous, self._fitter_of_previous = (modes, fit.params), fitter
        t["refine"] = t.get("refine", 0.0) + perf_counter() - t0
        res = PoseResult(hull, idx, proba, angles, root, centres, conf, before, final.joints, final, t,
                         joints_fit=fit.joints, refined=final is not fit, track_input=(fit, centres, weights, prepared),
                         turned=turned)
        return res if self.deferred else self.complete(res)

    def _centres_and_fit(self, hull, pts, idx, proba, angles, t, warm=None):
        """(modes, confidence, part centres, joints from the centres, fit weights, skeleton fit): mean-shift
        and the skeleton fit of one hypothesis (``warm``: the previous frame's (modes, params))."""
        s = self.settings
        Rz = yaw_matrix(float(angles[2]))
        fitter = self._fitter
        t0 = perf_counter()
        modes, conf = mean_shift(pts[idx], proba, np.asarray(s.bandwidths, dtype=np.float64),
                                 min_prob=np.asarray(0.0 if s.min_prob is None else s.min_prob, dtype=np.float64),
                                 start=None if warm is None else warm[0], reference=self.reference)
        centres = modes + np.asarray(s.part_offsets, dtype=np.float64) @ Rz.T
        before = joint_estimates(centres)
        t["mean_shift"] = t.get("mean_shift", 0.0) + perf_counter() - t0
        t0 = perf_counter()
        weights = conf / max(np.median(conf), 1e-12)
        fit = fitter.fit(centres, weights=weights, orientation=euler_to_matrix(angles),
                         init=None if warm is None or fitter is not self._fitter_of_previous else warm[1], hull=hull)
        t["fit"] = t.get("fit", 0.0) + perf_counter() - t0
        return modes, conf, centres, before, weights, fit

    def _turned(self, hull, idx, first, orientation, refiner, prepared, p, t):
        """The upside-down hypothesis (``models.pose.turned``): labels, centres and fit on the hull turned
        over, turned back and refined against the masks; its (probabilities, angles, root, modes,
        confidence, centres, joints from the centres, weights, fit, refined params, cost) if it wins
        (``turned.keep_turned``; an orientation given, which is upside down for it to be tried, decides
        alone), else None. ``orientation``: the one given, or None; ``t`` receives its stages' seconds."""
        from models.fit.subject_shape import fit_result

        hull_t, d = turned_mod.turn_hull(hull)
        pts_t = hull_t.centres()
        given = None if orientation is None else turned_mod.turn_orientation(orientation)
        angles_t, root_t, proba_t, first_t = self._labels(hull_t, pts_t, idx, given, t)
        if orientation is None and not turned_mod.sure_enough(first, first_t):
            return None             # before the fit and the solve: the turned labels alone refuse it
        modes_t, conf, centres_t, before_t, weights, fit_t = self._centres_and_fit(hull_t, pts_t, idx, proba_t,
                                                                                    angles_t, t)
        fit = replace(fit_result(refiner.fitter, turned_mod.turn_back_params(fit_t.params, d)),
                      stage_costs=list(fit_t.stage_costs), seconds=fit_t.seconds)
        centres = turned_mod.turn_back_points(centres_t, d)
        p_t, cost_t = refiner.solve(fit, centres, weights, prepared)
        if orientation is None and not turned_mod.keep_turned(first, first_t, refiner.silhouette_cost(p, prepared),
                                                              refiner.silhouette_cost(p_t, prepared),
                                                              refiner.result(fit, p_t, cost_t, 0.0).joints):
            return None             # (an orientation given upside down says which way up: no test)
        angles = np.asarray(orientation, dtype=np.float64) if orientation is not None else \
            turned_mod.turn_orientation(angles_t)
        return (proba_t, angles, turned_mod.turn_back_points(root_t, d), turned_mod.turn_back_points(modes_t, d),
                conf, centres, turned_mod.turn_back_points(before_t, d), weights, fit, p_t, cost_t)

    def complete(self, res: PoseResult) -> PoseResult:
        """The stages of a frame that depend on the frames before it, after its own estimate ``res``
        (``estimate_hull`` runs them at once; with ``deferred`` set it stops before them, so a sequence's
        worker processes estimate frames and one process completes them in order): the tracked solve from
        the previous frame's refined pose (``Refiner.track``), the shape stage while the subject's body is
        unknown, and the subject's update. Sets the track for the next frame."""
        s = self.settings
        t = dict(res.timings)
        if res.track_input is None or res.fit is None:
            raise ValueError("PoseEstimator.complete: this result is complete already (or not an estimate_hull one)")
        fit, centres, weights, prepared = res.track_input
        final: FitResult = res.fit
        t0 = perf_counter()
        if res.refined and s.track and self._track is not None:
            refiner = self._refiner_for(self._fitter)
            p, cost = refiner.track(fit, centres, weights, prepared, self._track, final.params, final.stage_costs[-1])
            final = refiner.result(fit, p, cost, final.seconds + perf_counter() - t0)
        t["refine"] = t.get("refine", 0.0) + perf_counter() - t0
        t0 = perf_counter()
        body = None
        if res.refined and s.subject_shape and self.subject_coeffs is None and prepared is not None:
            shaped, coeffs, refused = self._frame_shape(final, centres, weights, prepared, res.joints_before,
                                                        res.hull)
            if coeffs is not None:
                final, body = shaped, {**self._body_summary(coeffs), "source": "this frame's silhouettes"}
            else:
                body = {**self.subject_body(), "shape_fit_refused": refused}
        t["shape"] = perf_counter() - t0
        self._track = final.params.copy() if res.refined else None
        self._update_subject(res.joints_before)
        t["total"] = sum(t.get(k, 0.0) for k in STAGES)
        return replace(res, joints=final.joints, fit=final, timings=t, body=body or self.subject_body(),
                       track_input=None)

    def _frame_shape(self, fit: FitResult, centres, weights, views, joints_before, hull):
        """(the pose re-fitted together with this frame's own shape coefficients, the coefficients, None):
        one ``fit_subject_shape`` solve on this frame's masks (``views``: ``refine.prepare_views``'s), from
        the frames' mean so far (or the
        joint-based estimate); the coefficients are kept for the subject's body. (fit, None, why: the
        fitted stature and the hull's height, metres) when the fitted stature
        exceeds the hull's height over ``UPRIGHT_RATIO``: masks alone cannot tell a tall body folded
        from a short one standing (a long dress drew a 1.98 m kneeling body round a 1.51 m woman), so a
        body much taller than the hull is not believed; such frames keep the current body."""
        from models.fit.subject_shape import ShapeFrame, fit_result, fit_subject_shape

        rcfg = self._refine_config()
        c0 = (np.mean(self._shape_coeffs, axis=0) if self._shape_coeffs
              else fit_subject_skeleton(self.prior, joints_before[None]))
        frame = ShapeFrame(fit.params, centres, weights, views)
        coeffs, poses = fit_subject_shape(self.prior, [frame], c0, self.fit_config, rcfg)
        k = hull.ijk[:, 2]
        height = (int(k.max()) - int(k.min()) + 1) * hull.size
        stature = self.prior.stature(coeffs)
        if stature is not None and stature > height / UPRIGHT_RATIO:
            refused = {"stature_m": round(stature, 4), "hull_height_m": round(height, 4),
                       "rule": f"stature <= hull height / {UPRIGHT_RATIO}"}
            if not _upright(fit.joints):
                self._bent_coeffs.append(coeffs)
                return fit, None, refused
            # an upright torso: the person stands, so the hull's height is their stature
            coeffs, poses = fit_subject_shape(self.prior, [frame], c0, self.fit_config, rcfg, stature=height)
            stature = self.prior.stature(coeffs)
            if stature is not None and stature > height / UPRIGHT_RATIO:
                return fit, None, refused
        self._shape_coeffs.append(coeffs)
        out = fit_result(self.fitter_for(coeffs), poses[0])
        return replace(out, stage_costs=list(fit.stage_costs), seconds=fit.seconds), coeffs, None

    def _body_summary(self, coeffs) -> dict:
        from models.fit.subject_shape import body_summary

        return body_summary(self.prior, coeffs)

    def refine(self, fit: FitResult, centres: np.ndarray, weights: np.ndarray, silhouettes: Sequence[np.ndarray],
               cameras: Sequence[Camera], fitter: SkeletonFitter | None = None,
               previous: np.ndarray | None = None, prepared: Any = None) -> FitResult:
        """The skeleton fit ``fit`` re-posed to explain the masks (``models.fit.refine``), on the skeleton of
        ``fitter`` (default: the current subject's), which must be the one ``fit`` was fitted on; previous:
        the previous frame's refined params, a second start with a temporal term (tracking); prepared:
        ``refine.prepare_views`` of these masks when already made (else they are prepared here)."""
        from models.fit.refine import prepare_views

        refiner = self._refiner_for(fitter or self._fitter)
        views = prepared if prepared is not None else prepare_views(silhouettes, cameras, refiner.config)
        return refiner.refine(fit, centres, weights, views, previous=previous)

    def _refiner_for(self, fitter: SkeletonFitter):
        """The refinement's ``Refiner`` on ``fitter``'s skeleton (kept while the fitter and settings stay)."""
        from models.fit.refine import Refiner

        cfg = self._refine_config()
        if self._refiner is None or self._refiner.fitter is not fitter or self._refiner.config != cfg:
            self._refiner = Refiner(fitter, cfg)
        return self._refiner

    def _refine_config(self):
        """The refinement's ``RefineConfig`` under these settings."""
        from models.fit.refine import RefineConfig

        return RefineConfig(iterations=self.settings.refine_iterations)
