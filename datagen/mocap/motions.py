"""Built-in procedural motions on the cmu_mb rig, and the registry that resolves a motion source.

Why: a machine without BVH files (CI, a fresh clone) still needs varied, plausible poses to render.
These are joint-angle curves in the project convention (``models.skeleton``: local rotations in
world-aligned rest frames; the body faces -Y, its left is +X, Z up), not captured motion: sinusoidal
hip / knee / shoulder / elbow swings, root translation along -Y for walk and jog, yaw for the turn.

Sign conventions used below (rotation about world axes at the joint, right-hand rule):
- hip / shoulder flexion (limb forward, towards -Y) = negative rotation about +X;
- knee flexion (shin backwards) = positive about +X; elbow flexion is absolute (0 = straight), about the
  axis normal to the rest upper arm and forearm;
- the arms rest in MakeHuman's A-pose (~50 degrees below horizontal); "arms down" rotates the left arm
  about +Y (and the right about -Y) by ``ARM_DOWN_DEG`` so they hang near the sides.

Root height: the stance leg (the longer vertical extent of the two legs, from nominal base-mesh
segment lengths) touches the floor, so the pelvis bobs naturally and the feet stay near z = 0.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from datagen.mocap.retarget import RetargetConfig, RigMotion, retarget
from models.skeleton import BONE_INDEX, BONES

ARM_DOWN_DEG = 32.0
#: Nominal base-mesh (hm08 rest, cmu_mb rig) lengths, metres: pelvis-centre-to-hip drop, thigh, shin,
#: ankle to the lowest rest joint (toe tip).
HIP_DROP, THIGH, SHIN, ANKLE = 0.024, 0.42, 0.383, 0.055
#: Rest leg splay of the base mesh (thigh from vertical; shin relative to the thigh), degrees.
THIGH_ADDUCT_DEG, SHIN_ADDUCT_DEG = 6.5, 2.8
#: Nominal rest directions of the left upper arm and forearm (base mesh): the A-pose elbow is already
#: ~47 degrees flexed, so elbow angles below are absolute and the rest bend is undone first.
_UPPER_L = np.array([0.145, 0.002, -0.176])
_FORE_L = np.array([0.118, -0.163, -0.104])


def _elbow_axis_and_rest(upper, fore):
    u, f = upper / np.linalg.norm(upper), fore / np.linalg.norm(fore)
    axis = np.cross(f, u)
    return axis / np.linalg.norm(axis), float(np.degrees(np.arccos(np.clip(u @ f, -1, 1))))


ELBOW_AXIS_L, ELBOW_REST_DEG = _elbow_axis_and_rest(_UPPER_L, _FORE_L)
ELBOW_AXIS_R = _elbow_axis_and_rest(_UPPER_L * [-1, 1, 1], _FORE_L * [-1, 1, 1])[0]


def _rot(axis: str, deg: np.ndarray) -> np.ndarray:
    """(F, 3, 3) rotations about a world axis by (F,) degrees."""
    return Rotation.from_euler(axis, np.asarray(deg, float).reshape(-1, 1), degrees=True).as_matrix()


def _axis_rot(axis: np.ndarray, deg: np.ndarray) -> np.ndarray:
    """(F, 3, 3) rotations about a fixed unit axis (3,) by (F,) degrees."""
    return Rotation.from_rotvec(np.radians(np.asarray(deg, float)).reshape(-1, 1) * axis).as_matrix()


class _Pose:
    """Accumulates per-bone local rotations (F, 31, 3, 3) for F frames."""

    def __init__(self, n: int):
        self.R = np.broadcast_to(np.eye(3), (n, len(BONES), 3, 3)).copy()

    def apply(self, bone: str, R: np.ndarray) -> None:
        """Pre-multiply (rotate in the world-aligned rest frame after what is there)."""
        i = BONE_INDEX[bone]
        self.R[:, i] = R @ self.R[:, i]


def _legs(p: _Pose, hip_l, knee_l, hip_r, knee_r) -> np.ndarray:
    """Set sagittal hip and knee angles (F,) degrees; returns the root height (F,) metres.

    The rest legs stand apart (ankles ~0.11 m outside the hips); they are first adducted so the ankles
    come under the hips, as in a normal stance.
    """
    n = np.shape(hip_l)[0]
    p.apply("LeftUpLeg", _rot("y", np.full(n, THIGH_ADDUCT_DEG)))
    p.apply("LeftLeg", _rot("y", np.full(n, SHIN_ADDUCT_DEG)))
    p.apply("RightUpLeg", _rot("y", np.full(n, -THIGH_ADDUCT_DEG)))
    p.apply("RightLeg", _rot("y", np.full(n, -SHIN_ADDUCT_DEG)))
    p.apply("LeftUpLeg", _rot("x", -hip_l))
    p.apply("LeftLeg", _rot("x", knee_l))
    p.apply("RightUpLeg", _rot("x", -hip_r))
    p.apply("RightLeg", _rot("x", knee_r))
    # keep the feet level (undo the shin's pitch), so the sole, not the toe tip, meets the floor
    p.apply("LeftFoot", _rot("x", hip_l - knee_l))
    p.apply("RightFoot", _rot("x", hip_r - knee_r))

    def extent(h, k):
        return THIGH * np.cos(np.radians(h)) + SHIN * np.cos(np.radians(h - k))

    return HIP_DROP + ANKLE + np.maximum(extent(hip_l, knee_l), extent(hip_r, knee_r))


def _arms(p: _Pose, flex_l, elbow_l, flex_r, elbow_r, down_l=None, down_r=None) -> None:
    """Arms brought down from the A-pose, then sagittal shoulder flexion and elbow flexion (degrees)."""
    n = p.R.shape[0]
    dl = np.full(n, ARM_DOWN_DEG) if down_l is None else down_l
    dr = np.full(n, ARM_DOWN_DEG) if down_r is None else down_r
    p.apply("LeftArm", _rot("x", -flex_l) @ _rot("y", dl))
    p.apply("RightArm", _rot("x", -flex_r) @ _rot("y", -dr))
    # positive about cross(fore, upper) turns the forearm towards the upper arm's line (extension)
    p.apply("LeftForeArm", _axis_rot(ELBOW_AXIS_L, ELBOW_REST_DEG - np.asarray(elbow_l)))
    p.apply("RightForeArm", _axis_rot(ELBOW_AXIS_R, ELBOW_REST_DEG - np.asarray(elbow_r)))


def _gait(name, n, fps, period, speed, hip_amp, knee_amp, knee_base, arm_amp, elbow, lean) -> RigMotion:
    t = np.arange(n) / fps
    ph = 2 * np.pi * t / period
    p = _Pose(n)
    hip_l = hip_amp * np.sin(ph)
    hip_r = -hip_l
    # knee bends most while the leg swings forward (hip flexion rising)
    knee_l = knee_base + knee_amp * np.clip(np.cos(ph), 0, None) ** 2
    knee_r = knee_base + knee_amp * np.clip(-np.cos(ph), 0, None) ** 2
    z = _legs(p, hip_l, knee_l, hip_r, knee_r)
    _arms(p, -arm_amp * np.sin(ph), np.full(n, elbow), arm_amp * np.sin(ph), np.full(n, elbow))
    p.apply("LowerBack", _rot("x", np.full(n, -lean)))          # lean forward
    p.apply("Spine", _rot("z", 4.0 * np.sin(ph)))                # torso counter-rotation
    root = np.stack([np.zeros(n), -speed * t, z], axis=1)
    return RigMotion(name=name, source="builtin", scheme="builtin", fps=float(fps), rotations=p.R,
                     root_position=root, synthetic=True)


def walk(n_frames: int = 60, fps: float = 30.0) -> RigMotion:
    return _gait("walk", n_frames, fps, period=1.1, speed=1.3, hip_amp=22.0, knee_amp=45.0, knee_base=5.0,
                 arm_amp=15.0, elbow=15.0, lean=3.0)


def jog(n_frames: int = 60, fps: float = 30.0) -> RigMotion:
    return _gait("jog", n_frames, fps, period=0.72, speed=2.6, hip_amp=30.0, knee_amp=70.0, knee_base=15.0,
                 arm_amp=30.0, elbow=80.0, lean=8.0)


def box(n_frames: int = 60, fps: float = 30.0) -> RigMotion:
    """Guard with fists up, alternating straight punches (period 0.8 s), knees slightly bent."""
    n = n_frames
    t = np.arange(n) / fps
    ph = 2 * np.pi * t / 0.8
    p = _Pose(n)
    z = _legs(p, np.full(n, 15.0), np.full(n, 25.0), np.full(n, 5.0), np.full(n, 20.0))
    p.apply("LeftUpLeg", _rot("z", np.full(n, 8.0)))
    p.apply("RightUpLeg", _rot("z", np.full(n, -8.0)))
    punch_l = np.clip(np.sin(ph), 0, None) ** 2
    punch_r = np.clip(-np.sin(ph), 0, None) ** 2
    _arms(p, 50 + 35 * punch_l, 110 - 100 * punch_l, 50 + 35 * punch_r, 110 - 100 * punch_r,
          down_l=np.full(n, 45.0), down_r=np.full(n, 45.0))
    p.apply("Hips", _rot("z", 20 + 10 * (punch_l - punch_r)))
    root = np.stack([np.zeros(n), np.zeros(n), z], axis=1)
    return RigMotion(name="box", source="builtin", scheme="builtin", fps=float(fps), rotations=p.R,
                     root_position=root, synthetic=True)


def turn(n_frames: int = 90, fps: float = 30.0) -> RigMotion:
    """Turn in place through a full circle (yaw about Z) with small alternating steps."""
    n = n_frames
    ph = 2 * np.pi * np.arange(n) / fps / 0.9
    p = _Pose(n)
    z = _legs(p, 10 * np.clip(np.sin(ph), 0, None), 25 * np.clip(np.sin(ph), 0, None),
              10 * np.clip(-np.sin(ph), 0, None), 25 * np.clip(-np.sin(ph), 0, None))
    _arms(p, np.full(n, 5.0), np.full(n, 20.0), np.full(n, 5.0), np.full(n, 20.0))
    p.apply("Hips", _rot("z", np.linspace(0.0, 360.0, n)))
    root = np.stack([np.zeros(n), np.zeros(n), z], axis=1)
    return RigMotion(name="turn", source="builtin", scheme="builtin", fps=float(fps), rotations=p.R,
                     root_position=root, synthetic=True)


def arm_raise(n_frames: int = 60, fps: float = 30.0) -> RigMotion:
    """Both arms from the sides up sideways to above the head and back (one cycle per ``n_frames``)."""
    n = n_frames
    s = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(n) / max(n - 1, 1))     # 0 -> 1 -> 0
    p = _Pose(n)
    z = _legs(p, np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n))
    down = ARM_DOWN_DEG - 150.0 * s                                      # negative = above A-pose
    _arms(p, np.zeros(n), 10 * np.ones(n), np.zeros(n), 10 * np.ones(n), down_l=down, down_r=down)
    root = np.stack([np.zeros(n), np.zeros(n), z], axis=1)
    return RigMotion(name="arm_raise", source="builtin", scheme="builtin", fps=float(fps), rotations=p.R,
                     root_position=root, synthetic=True)


#: name -> generator(n_frames, fps)
BUILTIN: dict[str, Callable[[int, float], RigMotion]] = {
    "walk": walk, "jog": jog, "box": box, "turn": turn, "arm_raise": arm_raise,
}


def make_motion(name: str, n_frames: int, fps: float) -> RigMotion:
    if name not in BUILTIN:
        raise KeyError(f"unknown builtin motion {name!r}; expected one of {', '.join(BUILTIN)}")
    return BUILTIN[name](n_frames, fps)


def builtin_motions(fps: float = 30.0, seconds: float = 2.0) -> list[RigMotion]:
    """Every built-in motion, ``seconds`` long at ``fps`` (the turn takes 1.5x as long)."""
    n = max(int(round(seconds * fps)), 2)
    return [make_motion(k, int(n * 1.5) if k == "turn" else n, fps) for k in BUILTIN]


def motion_source(spec: str, fps: float = 30.0, rest_heads=None, rest_tails=None,
                  config: RetargetConfig | None = None, max_frames: int | None = None):
    """Resolve a motion source: "builtin" or a directory of BVH files. Returns (motions, errors).

    BVH files are retargeted onto the rig rest skeleton (31, 3) heads/tails, metres, floor-referenced
    (lowest body vertex at z = 0; the base mesh's, lifted so, when not given). Unreadable or unmappable
    files land in ``errors`` (exceptions naming the file).
    """
    if spec == "builtin":
        return builtin_motions(fps), []
    from datagen.mocap import bvh

    if rest_heads is None or rest_tails is None:
        from datagen.body import assets
        from datagen.body.makehuman import floor_base_body

        base = floor_base_body(assets.mpfb2_dir())   # floor-referenced, as retarget's grounding expects
        rest_heads, rest_tails = base.heads, base.tails
    cfg = config or RetargetConfig(fps=fps)
    path = Path(spec).expanduser()
    if not path.is_dir():
        return [], [bvh.BvhError(path, None, 'expected "builtin" or a directory of BVH files')]
    parsed, errors = bvh.load_bvh_dir(path, max_frames=max_frames)
    out: list[RigMotion] = []
    for m in parsed:
        try:
            out.append(retarget(m, rest_heads, rest_tails, cfg))
        except ValueError as e:
            errors.append(e)
    return out, errors
