"""Skeleton fit to part centres (the paper's eq. 3) by Levenberg-Marquardt, and the subject skeleton.

Parameters: root translation (3), root rotation (axis-angle, 3) and an axis-angle per free bone
(``FREE_BONES``: spine, neck, head, clavicles, arms, hands, legs, feet — the bones that move a part
target). Hip joints, toes and fingers stay at rest: no part observes them.

Cost (all as least-squares residuals, so scipy's ``least_squares`` solves it):
1. joint parts: sqrt(alpha_1 w_k) (J_k(theta) - c_k) for the 11 joint parts;
2. segment parts: sqrt(alpha_2 w_k) ((J_k1 + J_k2) / 2 - c_k), alpha_2 = 2 alpha_1 (the paper);
3. self-intersection of tapered cylinders for ``PAIRS``: sqrt(alpha_3) max(0, R_1 + R_2 - D_12), D_12 the
   shortest distance between the two segment axes, R the radii at the closest points. A hinge, not
   the paper's indicator, so LM has a gradient to follow;
4. joint-angle limits: sqrt(alpha_4) (max(0, a - hi) + max(0, lo - a)) per anatomical component a
   (flexion, abduction, twist) of each bone's local rotation;
plus a small damping sqrt(lam) (theta - theta_init) that pins the unobservable DOFs (bone twist).

Stages (the paper adds terms and DOFs in stages): (1) root only, against the torso and head parts;
(2) aim each limb bone at its part centres (closed form), then all DOFs with the data terms;
(3) all DOFs with every term. The Jacobian is a forward difference computed in one batched forward
kinematics call (all perturbations at once). With numba the solver itself runs compiled
(``_lm_kernels.lm_fit``: MINPACK's lmder as scipy's ``least_squares(method="lm")`` runs it, same steps;
scipy's per-call machinery and the Python callbacks cost as much as the algebra), so a frame fits in
~15 ms; ``reference=True`` (or another method / loss) runs scipy.

Anatomical frames (``SkeletonPrior.limit_frames``): for a bone with rest direction d, the flexion axis
is the world X axis made orthogonal to d (the elbow: the normal of the rest upper arm and forearm), the
abduction axis d x flex, the twist axis d. Right-side frames are the mirror images of the left ones,
so one table of limits serves both sides. Signs (left side): hip flexion (thigh forward) < 0, knee
flexion > 0, spine forward bend > 0, elbow flexion > 0 relative to MakeHuman's already bent rest
elbow, hip abduction > 0. The ranges (``LIMITS``, radians) come from data: ``joint_limits.json``, the
range of every CMU capture's poses in this parametrisation, left and right pooled (mirrored), plus a
margin (``scripts/derive_joint_limits.py``); checked in the tests to leave every CMU frame and every
built-in motion unpenalised and to penalise impossible poses.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path
from time import perf_counter
from types import SimpleNamespace

import numpy as np

from models.body.parts import JOINT_PARTS, N_PARTS, PART_INDEX, PART_TABLE, PARTS, SEGMENT_PARTS
from models.body.rotations import align_rotation, matrix_to_rotvec, rotvec_to_matrix
from models.body.skeleton import BONE_INDEX, BONES, H36M_JOINTS, PARENTS, global_transforms, mirror_name
from models.errors import HullforgeError
from models.hull.distance import EMPTY_LOOKUP, HullDistance

FREE_BONES: tuple[str, ...] = (
    "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand",
    "LeftUpLeg", "LeftLeg", "LeftFoot", "RightUpLeg", "RightLeg", "RightFoot",
)
FREE_INDEX = np.array([BONE_INDEX[b] for b in FREE_BONES])
N_PARAMS = 6 + 3 * len(FREE_BONES)

#: The left / centre bones with a limit row (right bones take the mirror of the left row).
LIMITED_BONES: tuple[str, ...] = tuple(b for b in FREE_BONES if mirror_name(b) == b or mirror_name(b)[0] == "R")
#: The joint-limit table shipped with the package (written by ``scripts/derive_joint_limits.py``).
JOINT_LIMITS_FILE = Path(__file__).with_name("joint_limits.json")
JOINT_LIMITS_FORMAT = "hullforge-joint-limits/1"


class JointLimitsError(HullforgeError):
    """A joint-limit file is unreadable or malformed; names the file, the field and what was expected."""


def load_joint_limits(path=JOINT_LIMITS_FILE) -> dict[str, tuple[tuple[float, float], ...]]:
    """Bone -> ((lo, hi) flexion, (lo, hi) abduction, (lo, hi) twist) radians, left / centre bones.

    Plain JSON (never code). The ranges are the CMU captures' (mirrored, plus a margin; the file's
    ``provenance`` says which files and how much), not textbook ranges: hand-set ones rejected real
    modern-dance poses.
    """
    import json

    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError) as e:
        raise JointLimitsError(f"{path}: cannot read joint limits ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != JOINT_LIMITS_FORMAT:
        raise JointLimitsError(f"{path}: field 'format': expected {JOINT_LIMITS_FORMAT!r}")
    bones = doc.get("limits")
    if not isinstance(bones, dict) or not bones:
        raise JointLimitsError(f"{path}: field 'limits': expected an object bone -> [[lo, hi] x 3]")
    out = {}
    for bone, rows in bones.items():
        try:
            a = np.asarray(rows, dtype=np.float64)
        except (TypeError, ValueError):
            a = None
        if bone not in LIMITED_BONES:
            raise JointLimitsError(f"{path}: field 'limits.{bone}': expected one of {', '.join(LIMITED_BONES)}")
        if a is None or a.shape != (3, 2) or not np.all(np.isfinite(a)) or np.any(a[:, 0] > a[:, 1]):
            raise JointLimitsError(f"{path}: field 'limits.{bone}': expected 3 finite [lo, hi] pairs, lo <= hi")
        out[bone] = tuple((float(lo), float(hi)) for lo, hi in a)
    missing = [b for b in LIMITED_BONES if b not in out]
    if missing:
        raise JointLimitsError(f"{path}: field 'limits': missing bones {', '.join(missing)}")
    return out


#: Limits (radians) of (flexion, abduction, twist) per left / centre bone; right bones mirror them.
LIMITS: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = load_joint_limits()

#: Tapered cylinders: name -> (axis start (bone, end), axis end (bone, end), parts whose rest vertices
#: give the radii).
CYLINDERS: dict[str, tuple[tuple[str, str], tuple[str, str], tuple[str, ...]]] = {
    "L_UArm": (("LeftArm", "head"), ("LeftForeArm", "head"), ("LU_Arm",)),
    "L_WArm": (("LeftForeArm", "head"), ("LeftHand", "head"), ("LW_Arm",)),
    "R_UArm": (("RightArm", "head"), ("RightForeArm", "head"), ("RU_Arm",)),
    "R_WArm": (("RightForeArm", "head"), ("RightHand", "head"), ("RW_Arm",)),
    "L_ULeg": (("LeftUpLeg", "head"), ("LeftLeg", "head"), ("LU_Leg",)),
    "L_WLeg": (("LeftLeg", "head"), ("LeftFoot", "head"), ("LW_Leg",)),
    "R_ULeg": (("RightUpLeg", "head"), ("RightLeg", "head"), ("RU_Leg",)),
    "R_WLeg": (("RightLeg", "head"), ("RightFoot", "head"), ("RW_Leg",)),
    "Torso": (("Hips", "head"), ("Neck", "head"), ("LU_Torso", "RU_Torso", "LW_Torso", "RW_Torso")),
}
#: Pairs that can intersect (the paper's set C): legs with each other, arms with the torso and each other.
PAIRS: tuple[tuple[str, str], ...] = (
    ("L_ULeg", "R_ULeg"), ("L_WLeg", "R_WLeg"), ("L_ULeg", "R_WLeg"), ("R_ULeg", "L_WLeg"),
    ("L_UArm", "Torso"), ("L_WArm", "Torso"), ("R_UArm", "Torso"), ("R_WArm", "Torso"),
    ("L_WArm", "R_WArm"), ("L_UArm", "R_WArm"), ("R_UArm", "L_WArm"),
)
#: Which percentile of the labelled vertices' distance to the axis is the radius: the torso is far from
#: round (wide, shallow), so its inscribed cylinder is taken; limbs take a low median.
RADIUS_PERCENTILE = {"Torso": 10.0}
LIMB_RADIUS_PERCENTILE = 35.0

#: Bone -> the joint its rotation aims (for the closed-form limb initialisation).
_AIM = {
    "LeftShoulder": ("LeftArm", "head"), "LeftArm": ("LeftForeArm", "head"),
    "LeftForeArm": ("LeftHand", "head"), "LeftHand": ("LeftHand", "tail"),
    "LeftUpLeg": ("LeftLeg", "head"), "LeftLeg": ("LeftFoot", "head"), "LeftFoot": ("LeftToeBase", "head"),
    "Neck": ("Neck1", "head"), "Neck1": ("Head", "head"), "Head": ("Head", "tail"),
}
_AIM.update({mirror_name(k): (mirror_name(v[0]), v[1]) for k, v in list(_AIM.items())})
_ROOT_PARTS = [PART_INDEX[p] for p in ("LU_Torso", "RU_Torso", "LW_Torso", "RW_Torso", "Neck",
                                       "L_Shoulder", "R_Shoulder", "LW_Head", "RW_Head")]


def _ref_index(ref: tuple[str, str]) -> int:
    """Index into the (62, 3) stack [heads; tails]."""
    return BONE_INDEX[ref[0]] + (len(BONES) if ref[1] == "tail" else 0)


def _part_matrix() -> np.ndarray:
    """(31, 62) averaging matrix: part targets = A @ [heads; tails]."""
    A = np.zeros((N_PARTS, 2 * len(BONES)))
    for i, p in enumerate(PARTS):
        refs = PART_TABLE[p][1]
        for r in refs:
            A[i, _ref_index(r)] += 1.0 / len(refs)
    return A


PART_MATRIX = _part_matrix()
H36M_REFS = np.array([_ref_index((bone, end)) for _, bone, end in H36M_JOINTS])
_JOINT_REFS = H36M_REFS.astype(np.int64)


def _mirror_axial(v: np.ndarray) -> np.ndarray:
    """Mirror image through x = 0 of an axial vector (rotation axis): (x, -y, -z)."""
    return v * np.array([1.0, -1.0, -1.0])


def _closest_params(p1, q1, p2, q2):
    """Parameters (s, t) in [0, 1] of the closest points of segments p1q1 and p2q2, (...,) each."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = np.einsum("...i,...i", d1, d1) + 1e-12
    e = np.einsum("...i,...i", d2, d2) + 1e-12
    f = np.einsum("...i,...i", d2, r)
    c = np.einsum("...i,...i", d1, r)
    b = np.einsum("...i,...i", d1, d2)
    den = a * e - b * b
    s = np.where(den > 1e-12, np.clip((b * f - c * e) / np.maximum(den, 1e-12), 0, 1), 0.0)
    t = (b * s + f) / e
    t_c = np.clip(t, 0, 1)
    s = np.where(t != t_c, np.clip((b * t_c - c) / a, 0, 1), s)
    return s, t_c


def _cylinder_radii(verts, labels, heads, tails) -> np.ndarray:
    """(S, n_cyl, 2) metres: the ``CYLINDERS`` radii (a percentile of the part-labelled vertices' distance
    to the axis, per half) of S rest bodies, verts (S, N, 3), heads / tails (S, 31, 3): all shapes at once,
    since the prior measures 21 of them at load."""
    S = len(verts)
    radii = np.zeros((S, len(CYLINDERS), 2))
    stack = np.concatenate([heads, tails], axis=1)
    for i, (name, (a, b, parts)) in enumerate(CYLINDERS.items()):
        p, q = stack[:, _ref_index(a)], stack[:, _ref_index(b)]
        v = verts[:, np.isin(labels, [PART_INDEX[x] for x in parts])]          # (S, n, 3)
        axis = q - p
        rel = v - p[:, None]
        s = np.clip(np.einsum("snk,sk->sn", rel, axis) / np.einsum("sk,sk->s", axis, axis)[:, None], 0, 1)
        dist = np.linalg.norm(rel - s[..., None] * axis[:, None], axis=2)
        pct = RADIUS_PERCENTILE.get(name, LIMB_RADIUS_PERCENTILE)
        whole = np.percentile(dist, pct, axis=1)
        for j, half in enumerate((s < 0.5, s >= 0.5)):     # a half of < 5 vertices takes the whole part
            part = np.nanpercentile(np.where(half, dist, np.nan), pct, axis=1) if half.any() else whole
            radii[:, i, j] = np.where(half.sum(axis=1) >= 5, part, whole)
    return radii


@dataclass
class SkeletonPrior:
    """What the body model says about skeletons (the paper's L and C).

    mean_heads/mean_tails: (31, 3) metres, mean rest skeleton. basis: (K, 62, 3) the skeleton part of
    the PCA (rest [heads; tails] = mean + sum_k c_k basis_k); sigma: (K,). radii: (n_cyl, 2) metres,
    tapered-cylinder radii at the axis start and end (``CYLINDERS`` order). limit_frames: (31, 3, 3)
    rows = flexion, abduction, twist axes in the bone's rest frame; limits: (31, 3, 2) radians.
    radii_basis (K, n_cyl, 2) and stature_basis (K,): the radii's and the standing height's change per
    unit coefficient (central differences at +-1 sigma of the mesh, so a subject's girth and stature
    follow its coefficients; linear in them like the skeleton), stature_mean: the mean body's height.
    """

    mean_heads: np.ndarray
    mean_tails: np.ndarray
    basis: np.ndarray
    sigma: np.ndarray
    radii: np.ndarray
    limit_frames: np.ndarray
    limits: np.ndarray
    radii_basis: np.ndarray | None = None
    stature_mean: float | None = None
    stature_basis: np.ndarray | None = None

    @classmethod
    def from_body(cls, body) -> SkeletonPrior:
        """Derive everything from a :class:`models.body.model.BodyModel` (mean shape for radii and frames)."""
        h0, t0 = body.bones()
        K = body.n_components
        hk, tk = body.bones(np.eye(K))
        basis = np.concatenate([hk - h0, tk - t0], axis=1)            # (K, 62, 3)
        verts = body.vertices()
        sigma = np.asarray(body.sigma, dtype=np.float64)
        C = np.concatenate([np.zeros((1, K)), np.diag(sigma), -np.diag(sigma)])        # mean, +1, -1 sigma
        V = body.vertices(C)
        H, T = body.bones(C)
        r = _cylinder_radii(V, body.labels, H, T)
        radii = r[0]
        radii_basis = (r[1: K + 1] - r[K + 1:]) / (2 * sigma[:, None, None])
        height = np.ptp(V[:, :, 2], axis=1)
        stature_basis = (height[1: K + 1] - height[K + 1:]) / (2 * sigma)
        frames, limits = _limit_frames(h0, t0)
        return cls(h0, t0, basis, sigma, radii, frames, limits, radii_basis, float(np.ptp(verts[:, 2])),
                   stature_basis)

    def skeleton(self, coeffs=None) -> tuple[np.ndarray, np.ndarray]:
        """Rest (heads, tails) (31, 3) metres for shape coefficients (default: the mean)."""
        flat = np.concatenate([self.mean_heads, self.mean_tails])
        if coeffs is not None:
            flat = flat + np.tensordot(np.asarray(coeffs, dtype=np.float64), self.basis, axes=1)
        return flat[: len(BONES)], flat[len(BONES):]

    def cylinder_radii(self, coeffs=None) -> np.ndarray:
        """(n_cyl, 2) metres: the cylinders' radii for shape coefficients (default: the mean), at least
        half the mean's (the linear model must not go thin or negative far from the mean)."""
        if coeffs is None or self.radii_basis is None:
            return self.radii
        r = self.radii + np.tensordot(np.asarray(coeffs, dtype=np.float64), self.radii_basis, axes=1)
        return np.maximum(r, 0.5 * self.radii)

    def stature(self, coeffs=None) -> float | None:
        """Standing height (metres, rest pose, top of the head to the soles) for shape coefficients."""
        if self.stature_mean is None:
            return None
        if coeffs is None or self.stature_basis is None:
            return float(self.stature_mean)
        return float(self.stature_mean + np.asarray(coeffs, dtype=np.float64) @ self.stature_basis)


def limit_frames(h0, t0, bones=None) -> np.ndarray:
    """(31, 3, 3) anatomical frames (rows: flexion, abduction, twist axes) for the rest skeleton (31, 3)
    heads and tails; identity for bones outside ``bones`` (default: the limited ones and their mirrors)."""
    frames = np.tile(np.eye(3), (len(BONES), 1, 1))
    x = np.array([1.0, 0, 0])
    for name in (LIMITS if bones is None else bones):
        i = BONE_INDEX[name]
        d = t0[i] - h0[i]
        d = d / np.linalg.norm(d)
        if name == "LeftForeArm":
            u = t0[BONE_INDEX["LeftArm"]] - h0[BONE_INDEX["LeftArm"]]
            f = np.cross(u, d)
        else:
            ref = x if abs(d @ x) < 0.9 else np.array([0, 0, 1.0])
            f = ref - (ref @ d) * d
        f /= np.linalg.norm(f)
        a = np.cross(d, f)
        frames[i] = np.stack([f, a, d])
        m = mirror_name(name)
        if m != name:
            frames[BONE_INDEX[m]] = _mirror_axial(frames[i])
    return frames


def _limit_frames(h0, t0):
    frames = limit_frames(h0, t0)
    limits = np.tile(np.array([-np.pi, np.pi]), (len(BONES), 3, 1))
    for name in LIMITS:
        limits[BONE_INDEX[name]] = np.array(LIMITS[name])
        limits[BONE_INDEX[mirror_name(name)]] = limits[BONE_INDEX[name]]
    return frames, limits


@dataclass
class FitConfig:
    """Weights of eq. 3 (alpha_2 = 2 alpha_1 always) and the solver's settings."""

    alpha1: float = 1.0
    alpha3: float = 1.0
    alpha4: float = 0.3
    damping: float = 1e-4
    method: str = "lm"
    loss: str = "linear"
    f_scale: float = 0.05
    max_nfev: int = 15
    #: Weight of the containment term (``models.hull.distance``: metres a fitted joint lies outside the
    #: hull), a fourth stage when the fit is given the hull and a joint is outside it; 0: no such stage.
    alpha_hull: float = 100.0
    hull_max_nfev: int = 10        # its own cap: 82.2 mm for +9.5 ms, 15 steps 82.0 mm for +13.6 ms (CMU test)
    tol: float = 1e-4
    min_weight: float = 0.2


@dataclass
class FitResult:
    """rotations (31, 3, 3) local; root (3,) metres; heads/tails (31, 3); joints (17, 3) metres, world;
    params (N_PARAMS,); cost per stage; seconds."""

    rotations: np.ndarray
    root: np.ndarray
    heads: np.ndarray
    tails: np.ndarray
    joints: np.ndarray
    params: np.ndarray
    stage_costs: list = field(default_factory=list)
    seconds: float = 0.0


@functools.cache
def _kernels():
    """The fit's compiled kernels in one namespace, on first use (``models._jit.kernels``)."""
    from models._jit import kernels

    _kinematics_kernels, _lm_kernels = kernels("models.fit._kinematics_kernels"), kernels("models.fit._lm_kernels")

    return SimpleNamespace(pose_batch=_kinematics_kernels.pose_batch, aim_bones=_kinematics_kernels.aim_bones,
                           fit_residuals=_lm_kernels.fit_residuals, lm_fit=_lm_kernels.lm_fit)


_PARENTS = np.asarray(PARENTS, dtype=np.int64)


def _part_refs():
    """PART_MATRIX as (31, 2) stack rows and (31, 2) weights (a single-ref part: its row twice, weight 0)."""
    refs = np.zeros((N_PARTS, 2), dtype=np.int64)
    w = np.zeros((N_PARTS, 2))
    for p, row in enumerate(PART_MATRIX):
        nz = np.flatnonzero(row)
        refs[p] = nz[0], nz[-1]
        w[p] = (row[nz[0]], 0.0) if len(nz) == 1 else (row[nz[0]], row[nz[1]])
    assert len({len(np.flatnonzero(r)) for r in PART_MATRIX} - {1, 2}) == 0
    return refs, w


_PART_REFS, _PART_W = _part_refs()
#: Forward-difference step of the fit's Jacobian (parameters are metres and radians).
_FD_STEP = 1e-6


class SkeletonFitter:
    """Fits one rest skeleton to part centres frame by frame (eq. 3)."""

    def __init__(self, prior: SkeletonPrior, rest_heads=None, rest_tails=None, config: FitConfig | None = None,
                 reference: bool = False, radii=None, scale: float = 1.0):
        self.prior = prior
        #: (n_cyl, 2) the cylinders' radii: the subject's (``SkeletonPrior.cylinder_radii``), default the mean's
        self.radii = np.ascontiguousarray(prior.radii if radii is None else radii, dtype=np.float64)
        #: the subject's stature over the mean body's: what scales the radii the body model does not vary
        #: per part (the refinement's head, neck, hand, foot and torso capsules)
        self.scale = float(scale)
        self.reference = reference  # numpy forward kinematics (the comparison path of the benchmarks)
        self.config = config or FitConfig()
        if rest_heads is None:
            rest_heads, rest_tails = prior.mean_heads, prior.mean_tails
        self.rest_heads = np.asarray(rest_heads, dtype=np.float64)
        self.rest_tails = np.asarray(rest_tails, dtype=np.float64)
        self._offsets = self.rest_tails - self.rest_heads
        cyl = list(CYLINDERS)
        self._pair_idx = np.array([(cyl.index(a), cyl.index(b)) for a, b in PAIRS])
        self._cyl_refs = np.array([(_ref_index(a), _ref_index(b)) for a, b, _ in CYLINDERS.values()])
        self._lim_bones = np.array([BONE_INDEX[b] for b in FREE_BONES])
        self._lim_frames = np.ascontiguousarray(prior.limit_frames[self._lim_bones], dtype=np.float64)
        self._lim_limits = np.ascontiguousarray(prior.limits[self._lim_bones], dtype=np.float64)
        alpha = np.full(N_PARTS, self.config.alpha1)
        alpha[list(SEGMENT_PARTS)] = 2.0 * self.config.alpha1
        self._alpha = alpha
        self._hull = None  # the containment stage's HullDistance, during a fit
        assert len(JOINT_PARTS) + len(SEGMENT_PARTS) == N_PARTS

    # -- forward kinematics ------------------------------------------------------------------------
    def pose(self, params: np.ndarray, reference: bool = False):
        """(B, N_PARAMS) -> (G (B, 31, 3, 3), stack (B, 62, 3) [heads; tails], local rotations).

        Compiled (``_kinematics_kernels.pose_batch``); ``reference=True`` is the numpy
        version (equal to ~1e-15 m: only the summation order of the 3 x 3 products differs)."""
        params = np.atleast_2d(np.asarray(params, dtype=np.float64))
        if not (reference or self.reference):
            return _kernels().pose_batch(np.ascontiguousarray(params), self.rest_heads, self._offsets, _PARENTS,
                                       FREE_INDEX)
        B = len(params)
        rot = np.tile(np.eye(3), (B, len(BONES), 1, 1))
        rot[:, 0] = rotvec_to_matrix(params[:, 3:6])
        rot[:, FREE_INDEX] = rotvec_to_matrix(params[:, 6:].reshape(B, -1, 3))
        G, heads = global_transforms(self.rest_heads, rot, params[:, :3])
        tails = heads + np.einsum("bnij,nj->bni", G, self._offsets)
        return G, np.concatenate([heads, tails], axis=1), rot

    def _residuals(self, params, centres, sw, terms):
        r = self._residuals_base(params, centres, sw, terms)
        if "hull" not in terms:
            return r
        _, stack, _ = self.pose(params)
        outside = self._hull(stack[:, H36M_REFS])                          # (B, 17) metres
        return np.concatenate([r, np.sqrt(self.config.alpha_hull) * outside], axis=1)

    def _residuals_base(self, params, centres, sw, terms):
        G, stack, _ = self.pose(params)
        if not self.reference:
            cfg = self.config
            return _kernels().fit_residuals(
                np.ascontiguousarray(params, dtype=np.float64), stack, _PART_REFS, _PART_W,
                np.ascontiguousarray(centres, dtype=np.float64), np.ascontiguousarray(sw, dtype=np.float64),
                self._cyl_refs, self._pair_idx, self.radii, self._lim_frames, self._lim_limits,
                np.ascontiguousarray(self._ref, dtype=np.float64), np.sqrt(cfg.alpha3), np.sqrt(cfg.alpha4),
                np.sqrt(cfg.damping), "intersect" in terms, "limits" in terms)
        B = len(stack)
        out = [((PART_MATRIX @ stack - centres) * sw[None, :, None]).reshape(B, -1)]
        if "intersect" in terms:
            ends = stack[:, self._cyl_refs]                               # (B, C, 2, 3)
            i, j = self._pair_idx[:, 0], self._pair_idx[:, 1]
            p1, q1, p2, q2 = ends[:, i, 0], ends[:, i, 1], ends[:, j, 0], ends[:, j, 1]
            s, t = _closest_params(p1, q1, p2, q2)
            dist = np.linalg.norm(p1 + s[..., None] * (q1 - p1) - p2 - t[..., None] * (q2 - p2), axis=-1)
            r = self.radii
            R1 = r[i, 0] + s * (r[i, 1] - r[i, 0])
            R2 = r[j, 0] + t * (r[j, 1] - r[j, 0])
            out.append(np.sqrt(self.config.alpha3) * np.maximum(0.0, R1 + R2 - dist))
        bones = params[:, 6:].reshape(B, -1, 3)
        if "limits" in terms:
            comp = np.einsum("nij,bnj->bni", self.prior.limit_frames[self._lim_bones], bones)
            lim = self.prior.limits[self._lim_bones]
            over = np.maximum(0.0, comp - lim[..., 1]) + np.maximum(0.0, lim[..., 0] - comp)
            out.append(np.sqrt(self.config.alpha4) * over.reshape(B, -1))
        out.append(np.sqrt(self.config.damping) * (bones - self._ref[None]).reshape(B, -1))
        return np.concatenate(out, axis=1)

    def _compiled_lm(self) -> bool:
        """Whether ``_solve`` runs ``_lm_kernels.lm_fit`` (scipy's lm in one compiled call) instead of scipy."""
        cfg = self.config
        return not self.reference and cfg.method == "lm" and cfg.loss == "linear"

    #: The terms ``lm_kernels.fit_residuals`` computes; a term beyond them runs on scipy's path.
    _COMPILED_TERMS = frozenset({"intersect", "limits", "hull"})

    def _solve(self, x0, free, centres, sw, terms):
        # (non-finite inputs: scipy's checks and errors)
        if (self._compiled_lm() and set(terms) <= self._COMPILED_TERMS and np.isfinite(x0).all()
                and np.isfinite(centres).all() and np.isfinite(sw).all()):
            cfg = self.config
            cap = cfg.hull_max_nfev if "hull" in terms else cfg.max_nfev
            max_nfev = 100 * len(free) if cap is None else int(cap)  # scipy's default for lm
            hull = self._hull.lookup() if "hull" in terms else EMPTY_LOOKUP
            fit_args = (_PART_REFS, _PART_W, self._cyl_refs, self._pair_idx, self.radii, self._lim_frames,
                        self._lim_limits, np.ascontiguousarray(self._ref, dtype=np.float64), _JOINT_REFS, *hull)
            flags = np.array([np.sqrt(cfg.alpha3), np.sqrt(cfg.alpha4), np.sqrt(cfg.damping),
                              float("intersect" in terms), float("limits" in terms),
                              np.sqrt(cfg.alpha_hull) if "hull" in terms else 0.0])
            x, cost, _ = _kernels().lm_fit(
                np.ascontiguousarray(x0[free], dtype=np.float64), np.ascontiguousarray(x0, dtype=np.float64),
                np.ascontiguousarray(free, dtype=np.int64), self.rest_heads, self._offsets, _PARENTS, FREE_INDEX,
                np.ascontiguousarray(centres, dtype=np.float64), np.ascontiguousarray(sw, dtype=np.float64),
                fit_args, flags, float(cfg.tol), float(cfg.tol), 1e-8, max_nfev, 100.0, _FD_STEP)
            out = x0.copy()
            out[free] = x
            return out, float(cost)
        base = x0.copy()

        def full(x):
            p = np.broadcast_to(base, (len(x), len(base))).copy()
            p[:, free] = x
            return p

        def fun(x):
            return self._residuals(full(x[None]), centres, sw, terms)[0]

        def jac(x):
            h = _FD_STEP
            X = np.vstack([x, x + h * np.eye(len(x))])
            r = self._residuals(full(X), centres, sw, terms)
            return ((r[1:] - r[0]) / h).T

        robust = {} if self.config.loss == "linear" else {"loss": self.config.loss, "f_scale": self.config.f_scale}
        cap = self.config.hull_max_nfev if "hull" in terms else self.config.max_nfev
        from scipy.optimize import least_squares  # here: 0.4 s of imports a compiled fit never needs

        res = least_squares(fun, x0[free], jac=jac, method=self.config.method, **robust,
                            max_nfev=cap, ftol=self.config.tol, xtol=self.config.tol)
        out = base.copy()
        out[free] = res.x
        return out, float(res.cost)

    def _aim(self, params, targets):
        """Closed-form start: rotate each aimed bone (parents first) so it points at its target joint.

        Compiled (``_kinematics_kernels.aim_bones``, the same steps; ~1e-16 rad apart from this numpy / scipy loop)
        with the compiled solver."""
        if self._compiled_lm():
            aimed = [(k, name) for k, name in enumerate(FREE_BONES) if name in _AIM and _AIM[name] in targets]
            b = np.array([BONE_INDEX[name] for _, name in aimed], dtype=np.int64)
            ends = [(self.rest_tails if _AIM[n][1] == "tail" else self.rest_heads)[BONE_INDEX[_AIM[n][0]]]
                    for _, n in aimed]
            child = np.array(ends).reshape(-1, 3) - self.rest_heads[b]
            return _kernels().aim_bones(
                np.ascontiguousarray(params, dtype=np.float64), np.array([k for k, _ in aimed], dtype=np.int64), b,
                _PARENTS[b], np.ascontiguousarray(child), np.array([targets[_AIM[n]] for _, n in aimed]).reshape(-1, 3),
                self.rest_heads, self._offsets, _PARENTS, FREE_INDEX)
        p = params.copy()
        for k, name in enumerate(FREE_BONES):
            if name not in _AIM or _AIM[name] not in targets:
                continue
            b = BONE_INDEX[name]
            G, stack, _ = self.pose(p)
            gp = G[0, PARENTS[b]]
            child_rest = (self.rest_tails if _AIM[name][1] == "tail" else self.rest_heads)[BONE_INDEX[_AIM[name][0]]]
            u = gp @ (child_rest - self.rest_heads[b])
            want = targets[_AIM[name]] - stack[0, b]
            if np.linalg.norm(want) < 1e-6 or np.linalg.norm(u) < 1e-6:
                continue
            Rw = align_rotation(u, want)
            p[6 + 3 * k: 9 + 3 * k] = matrix_to_rotvec(gp.T @ Rw @ gp)
        return p

    def fit(self, centres, weights=None, orientation=None, init: np.ndarray | None = None,
            hull=None) -> FitResult:
        """Fit to part centres (31, 3) metres with per-part weights (31,) (default 1).

        orientation: (3, 3) root rotation estimate (body -> world) used at the start; init: a previous
        frame's params to start from instead (tracking); hull: the frame's VoxelGrid, for the containment
        stage (``FitConfig.alpha_hull``), which runs only when a fitted joint lies outside it.
        """
        t0 = perf_counter()
        c = np.asarray(centres, dtype=np.float64)
        w = np.ones(N_PARTS) if weights is None else np.clip(np.asarray(weights, float), self.config.min_weight, 1)
        sw = np.sqrt(self._alpha * w)
        costs = []
        if init is not None:
            p = np.asarray(init, dtype=np.float64).copy()
        else:
            p = np.zeros(N_PARAMS)
            if orientation is not None:
                p[3:6] = matrix_to_rotvec(np.asarray(orientation, dtype=np.float64))
            rest_torso = (PART_MATRIX @ np.concatenate([self.rest_heads, self.rest_tails]))[_ROOT_PARTS]
            R0 = rotvec_to_matrix(p[3:6])
            p[:3] = c[_ROOT_PARTS].mean(0) - (rest_torso - self.rest_heads[0]).mean(0) @ R0.T
        self._ref = p[6:].reshape(-1, 3).copy()
        if init is None:
            # Stage 1: root only, torso and head parts.
            sw1 = np.zeros(N_PARTS)
            sw1[_ROOT_PARTS] = sw[_ROOT_PARTS]
            p, cost = self._solve(p, np.arange(6), c, sw1, ())
            costs.append(cost)
            # Stage 2: aim the limbs, then every DOF against the data.
            p = self._aim(p, joint_estimates(c, as_refs=True))
            self._ref = p[6:].reshape(-1, 3).copy()
        p, cost = self._solve(p, np.arange(N_PARAMS), c, sw, ())
        costs.append(cost)
        # Stage 3: every DOF, every term.
        p, cost = self._solve(p, np.arange(N_PARAMS), c, sw, ("intersect", "limits"))
        costs.append(cost)
        if hull is not None and self.config.alpha_hull > 0 and len(hull) > 0:
            # Stage 4: joints outside the hull are wrong for certain (it contains the body); pull them in.
            self._hull = HullDistance(hull)
            try:
                joints = self.pose(p)[1][0, H36M_REFS]    # (the compiled lookup: no KD-tree to build)
                if np.any((self._hull.compiled(joints) if self._compiled_lm() else self._hull(joints)) > 0):
                    p, cost = self._solve(p, np.arange(N_PARAMS), c, sw, ("intersect", "limits", "hull"))
                    costs.append(cost)
            finally:
                self._hull = None
        G, stack, rot = self.pose(p)
        heads, tails = stack[0, : len(BONES)], stack[0, len(BONES):]
        return FitResult(rot[0], p[:3].copy(), heads, tails, stack[0, H36M_REFS], p, costs, perf_counter() - t0)

    def penalties(self, params) -> dict:
        """Intersection and limit residuals (unweighted) at params (N_PARAMS,): for checks and tests."""
        cfg = self.config
        self._ref = np.asarray(params)[6:].reshape(-1, 3)
        r = self._residuals(np.asarray(params)[None], np.zeros((N_PARTS, 3)), np.zeros(N_PARTS),
                            ("intersect", "limits"))[0]
        n = 3 * N_PARTS
        inter = r[n: n + len(PAIRS)] / np.sqrt(cfg.alpha3)
        lim = r[n + len(PAIRS): n + len(PAIRS) + 3 * len(FREE_BONES)] / np.sqrt(cfg.alpha4)
        return {"intersection": inter, "limits": lim.reshape(-1, 3)}


def params_from_pose(rotations, root) -> np.ndarray:
    """(31, 3, 3) local rotations + (3,) root -> (N_PARAMS,) (bones outside FREE_BONES are dropped)."""
    p = np.zeros(N_PARAMS)
    p[:3] = root
    p[3:6] = matrix_to_rotvec(rotations[0])
    p[6:] = matrix_to_rotvec(np.asarray(rotations)[FREE_INDEX]).reshape(-1)
    return p


def joint_estimates(centres, as_refs: bool = False):
    """Joints from part centres alone (31, 3) -> (17, 3) metres, H3.6M order (the "before the fit" pose).

    Joint parts give their joint; a segment part is the midpoint of two joints, so a joint that no part
    locates is extrapolated: hip = 2 * upper-leg centre - knee, thorax = 2 * upper-torso centre -
    shoulder, spine = 2 * lower-torso centre - hip, head top = 2 * upper-head centre - head base,
    head base = 2 * lower-head centre - neck; pelvis = mean of the hips. With ``as_refs`` returns a dict
    (bone, end) -> (3,) of every joint estimated, for the fit's initialisation.
    """
    c = np.asarray(centres, dtype=np.float64)

    def P(name):
        return c[PART_INDEX[name]]

    j: dict[tuple[str, str], np.ndarray] = {}
    for side, L in (("Left", "L"), ("Right", "R")):
        j[(f"{side}Arm", "head")] = P(f"{L}_Shoulder")
        j[(f"{side}ForeArm", "head")] = P(f"{L}_Elbow")
        j[(f"{side}Hand", "head")] = P(f"{L}_Wrist")
        j[(f"{side}Hand", "tail")] = 2 * P(f"{L}_Hand") - P(f"{L}_Wrist")
        j[(f"{side}Leg", "head")] = P(f"{L}_Knee")
        j[(f"{side}Foot", "head")] = P(f"{L}_Ankle")
        j[(f"{side}ToeBase", "head")] = 2 * P(f"{L}_Foot") - P(f"{L}_Ankle")
        j[(f"{side}UpLeg", "head")] = 2 * P(f"{L}U_Leg") - P(f"{L}_Knee")
    j[("Neck1", "head")] = P("Neck")
    j[("Neck", "head")] = np.mean([2 * P(f"{L}U_Torso") - P(f"{L}_Shoulder") for L in "LR"], axis=0)
    j[("Spine", "head")] = np.mean([2 * P(f"{L}W_Torso") - j[(f"{s}UpLeg", "head")]
                                    for L, s in (("L", "Left"), ("R", "Right"))], axis=0)
    j[("Head", "head")] = 2 * 0.5 * (P("LW_Head") + P("RW_Head")) - P("Neck")
    j[("Head", "tail")] = 2 * 0.5 * (P("LU_Head") + P("RU_Head")) - j[("Head", "head")]
    j[("Hips", "head")] = 0.5 * (j[("LeftUpLeg", "head")] + j[("RightUpLeg", "head")])
    if as_refs:
        return j
    return np.stack([j[(bone, end)] for _, bone, end in H36M_JOINTS])


#: Pairs of evaluation joints (H3.6M indices) whose distance does not change with pose (one rigid bone)
#: or hardly (across the spine), used to project joint estimates onto the skeleton subspace.
LENGTH_PAIRS: tuple[tuple[int, int], ...] = (
    (1, 2), (2, 3), (4, 5), (5, 6), (11, 12), (12, 13), (14, 15), (15, 16),   # limbs
    (8, 9), (9, 10), (1, 4), (11, 14), (0, 8), (8, 11), (8, 14),               # neck, head, hips, shoulders
)


def skeleton_lengths(joints) -> np.ndarray:
    """(..., 17, 3) -> (..., len(LENGTH_PAIRS)) metres."""
    j = np.asarray(joints)
    a, b = np.array(LENGTH_PAIRS).T
    return np.linalg.norm(j[..., a, :] - j[..., b, :], axis=-1)


def fit_subject_skeleton(prior: SkeletonPrior, joints, ridge: float = 0.05) -> np.ndarray:
    """Shape coefficients (K,) of the subject's skeleton from K frames of joint estimates (F, 17, 3).

    The paper's "project and back-project, take the mean": each frame's pose-invariant bone lengths are
    projected onto the PCA skeleton subspace (least squares over the coefficients, with a small ridge in
    units of sigma so noisy frames stay plausible), back-projected to a rest skeleton, and the skeletons
    averaged — because the skeleton is linear in the coefficients that is the mean coefficient vector.
    """
    from models.fit.lm import levenberg_marquardt

    J = np.asarray(joints, dtype=np.float64).reshape(-1, 17, 3)
    target = skeleton_lengths(J)
    K = len(prior.sigma)
    # the rest joints are linear in the coefficients, so each length's Jacobian is closed-form
    a, b = np.array(LENGTH_PAIRS).T
    flat0 = np.concatenate([prior.mean_heads, prior.mean_tails])[H36M_REFS]              # (17, 3)
    basis = np.asarray(prior.basis)[:, H36M_REFS]                                         # (K, 17, 3)
    D0 = flat0[a] - flat0[b]                                                               # (L, 3)
    Db = (basis[:, a] - basis[:, b]) * np.asarray(prior.sigma, dtype=np.float64)[:, None, None]   # (K, L, 3)

    def residuals(u, row):
        d = D0 + np.tensordot(u, Db, axes=1)
        n = np.linalg.norm(d, axis=-1)
        return np.concatenate([n - row, ridge * u]), d, n

    coeffs = []
    for row in target:
        def fun(u, row=row):
            return residuals(u, row)[0]

        def jac(u, row=row):
            r, d, n = residuals(u, row)
            Jl = np.einsum("lc,klc->lk", d / np.maximum(n, 1e-12)[:, None], Db)
            return r, np.concatenate([Jl, ridge * np.eye(K)])

        u, _ = levenberg_marquardt(fun, jac, np.zeros(K), 100, rtol=1e-12)
        coeffs.append(u * prior.sigma)
    return np.mean(coeffs, axis=0)
