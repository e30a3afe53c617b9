"""Built-in procedural motions on the cmu_mb rig, and the registry that resolves a motion source.

Why: a machine without BVH files (CI, a fresh clone) still needs varied, plausible poses to render.
These are joint-angle curves in the project convention (``models.body.skeleton``: local rotations in
world-aligned rest frames; the body faces -Y, its left is +X, Z up), not captured motion: walks, jogs and
a run at several speeds (along -Y, along left and right curves, one diagonal), turns both ways, jumps,
kicks, squats, bending, reaching, waving, boxing, sitting down and arm raises, built from sinusoidal and
raised-cosine hip / knee / spine / shoulder / elbow curves. Every frame stays inside the skeleton fit's
data-derived joint limits (``models/joint_limits.json``; tested), so the fit never fights a training pose.
Other headings, start positions and left/right mirrored copies come from ``datagen.mocap.transforms``.

Sign conventions used below (rotation about world axes at the joint, right-hand rule):
- hip / shoulder flexion (limb forward, towards -Y) = negative rotation about +X;
- knee flexion (shin backwards) = positive about +X; elbow flexion is absolute (0 = straight), about the
  axis normal to the rest upper arm and forearm;
- the arms rest in MakeHuman's A-pose (~50 degrees below horizontal); "arms down" rotates the left arm
  about +Y (and the right about -Y) by ``ARM_DOWN_DEG`` so they hang near the sides.

Root height: the stance leg (the longer vertical extent of the two legs, from nominal base-mesh
segment lengths) touches the floor, so the pelvis bobs naturally and the feet stay near z = 0 (a jump
adds a ballistic flight on top). Spine: a positive rotation about +X bends the spine forward (to -Y).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from datagen.mocap.retarget import RetargetConfig, RigMotion, retarget
from models.body.rotations import yaw_matrix
from models.body.skeleton import BONE_INDEX, BONES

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


def _motion(name, fps, p: _Pose, root) -> RigMotion:
    return RigMotion(name=name, source="builtin", scheme="builtin", fps=float(fps), rotations=p.R,
                     root_position=np.asarray(root, dtype=np.float64), synthetic=True)


def _smooth(x):
    """Smoothstep of x clipped to [0, 1]: eases in and out."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _bump(t, a, b):
    """0 -> 1 -> 0 over [a, b] (a raised cosine), 0 outside."""
    x = np.clip((np.asarray(t, float) - a) / (b - a), 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(2 * np.pi * x)


def _steer(m: RigMotion, speed: float, yaw_rate_deg_s: float) -> RigMotion:
    """Walk along a curve: the heading turns at ``yaw_rate_deg_s`` (positive = to the left, counter-
    clockwise from above) and the root travels forward along the heading at ``speed`` m/s."""
    n = m.n_frames
    psi = np.radians(yaw_rate_deg_s) * np.arange(n) / m.fps
    Q = np.stack([yaw_matrix(a) for a in psi])
    R = m.rotations.copy()
    R[:, 0] = Q @ R[:, 0]
    step = np.stack([-np.sin(psi) * -speed, np.cos(psi) * -speed], axis=1) / m.fps   # forward = Q @ (0, -v)
    xy = np.concatenate([np.zeros((1, 2)), np.cumsum(step[:-1], axis=0)])
    root = np.column_stack([xy, m.root_position[:, 2]])
    return RigMotion(name=m.name, source="builtin", scheme="builtin", fps=m.fps, rotations=R,
                     root_position=root, synthetic=True)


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
    p.apply("LowerBack", _rot("x", np.full(n, lean)))           # lean forward (+X bends the spine to -Y)
    p.apply("Spine", _rot("z", 4.0 * np.sin(ph)))                # torso counter-rotation
    root = np.stack([np.zeros(n), -speed * t, z], axis=1)
    return _motion(name, fps, p, root)


def walk(n_frames: int = 60, fps: float = 30.0) -> RigMotion:
    return _gait("walk", n_frames, fps, period=1.1, speed=1.3, hip_amp=22.0, knee_amp=45.0, knee_base=5.0,
                 arm_amp=15.0, elbow=15.0, lean=3.0)


def walk_slow(n_frames: int = 60, fps: float = 30.0) -> RigMotion:
    return _gait("walk_slow", n_frames, fps, period=1.35, speed=0.8, hip_amp=16.0, knee_amp=35.0,
                 knee_base=4.0, arm_amp=8.0, elbow=10.0, lean=2.0)


def walk_fast(n_frames: int = 60, fps: float = 30.0) -> RigMotion:
    return _gait("walk_fast", n_frames, fps, period=0.95, speed=1.8, hip_amp=27.0, knee_amp=55.0,
                 knee_base=6.0, arm_amp=25.0, elbow=35.0, lean=5.0)


def walk_curve_left(n_frames: int = 60, fps: float = 30.0) -> RigMotion:
    """A walk along a left-hand curve (heading turns 45 degrees per second counter-clockwise)."""
    m = _gait("walk_curve_left", n_frames, fps, period=1.1, speed=1.2, hip_amp=21.0, knee_amp=45.0,
              knee_base=5.0, arm_amp=15.0, elbow=15.0, lean=3.0)
    return _steer(m, 1.2, 45.0)


def walk_curve_right(n_frames: int = 60, fps: float = 30.0) -> RigMotion:
    """A walk along a right-hand curve (heading turns 45 degrees per second clockwise)."""
    m = _gait("walk_curve_right", n_frames, fps, period=1.1, speed=1.2, hip_amp=21.0, knee_amp=45.0,
              knee_base=5.0, arm_amp=15.0, elbow=15.0, lean=3.0)
    return _steer(m, 1.2, -45.0)


def jog(n_frames: int = 60, fps: float = 30.0) -> RigMotion:
    return _gait("jog", n_frames, fps, period=0.72, speed=2.6, hip_amp=30.0, knee_amp=70.0, knee_base=15.0,
                 arm_amp=30.0, elbow=80.0, lean=8.0)


def jog_slow(n_frames: int = 60, fps: float = 30.0) -> RigMotion:
    return _gait("jog_slow", n_frames, fps, period=0.8, speed=1.9, hip_amp=26.0, knee_amp=60.0,
                 knee_base=12.0, arm_amp=25.0, elbow=75.0, lean=6.0)


def jog_diagonal(n_frames: int = 60, fps: float = 30.0) -> RigMotion:
    """The jog turned 45 degrees clockwise (seen from above): heading to the front-right, towards -X -Y."""
    from datagen.mocap.transforms import place_motion

    m = _gait("jog_diagonal", n_frames, fps, period=0.75, speed=2.3, hip_amp=28.0, knee_amp=65.0,
              knee_base=14.0, arm_amp=28.0, elbow=80.0, lean=7.0)
    return place_motion(m, yaw=np.radians(-45.0))


def run(n_frames: int = 60, fps: float = 30.0) -> RigMotion:
    return _gait("run", n_frames, fps, period=0.66, speed=3.4, hip_amp=38.0, knee_amp=85.0, knee_base=18.0,
                 arm_amp=40.0, elbow=90.0, lean=11.0)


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
    return _motion("box", fps, p, root)


def _turn(name, n, fps, degrees) -> RigMotion:
    ph = 2 * np.pi * np.arange(n) / fps / 0.9
    p = _Pose(n)
    z = _legs(p, 10 * np.clip(np.sin(ph), 0, None), 25 * np.clip(np.sin(ph), 0, None),
              10 * np.clip(-np.sin(ph), 0, None), 25 * np.clip(-np.sin(ph), 0, None))
    _arms(p, np.full(n, 5.0), np.full(n, 20.0), np.full(n, 5.0), np.full(n, 20.0))
    p.apply("Hips", _rot("z", np.linspace(0.0, degrees, n)))
    root = np.stack([np.zeros(n), np.zeros(n), z], axis=1)
    return _motion(name, fps, p, root)


def turn(n_frames: int = 90, fps: float = 30.0) -> RigMotion:
    """Turn left in place through a full circle (counter-clockwise from above) with small steps."""
    return _turn("turn", n_frames, fps, 360.0)


def turn_right(n_frames: int = 90, fps: float = 30.0) -> RigMotion:
    """Turn right in place through a full circle (clockwise from above) with small steps."""
    return _turn("turn_right", n_frames, fps, -360.0)


def arm_raise(n_frames: int = 60, fps: float = 30.0) -> RigMotion:
    """Both arms from the sides up sideways to above the head and back (one cycle per ``n_frames``)."""
    n = n_frames
    s = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(n) / max(n - 1, 1))     # 0 -> 1 -> 0
    p = _Pose(n)
    z = _legs(p, np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n))
    down = ARM_DOWN_DEG - 135.0 * s                                      # negative = above A-pose
    _arms(p, np.zeros(n), 10 * np.ones(n), np.zeros(n), 10 * np.ones(n), down_l=down, down_r=down)
    root = np.stack([np.zeros(n), np.zeros(n), z], axis=1)
    return _motion("arm_raise", fps, p, root)


#: Jump: standing height of the flight's apex above the standing pelvis, metres, and the cycle, seconds.
JUMP_HEIGHT, JUMP_PERIOD = 0.30, 1.4


def jump(n_frames: int = 60, fps: float = 30.0) -> RigMotion:
    """Vertical jumps in place: crouch, push off, flight (ballistic, apex ``JUMP_HEIGHT``), land, stand."""
    n = n_frames
    t = (np.arange(n) / fps) % JUMP_PERIOD / JUMP_PERIOD              # phase 0..1 per jump
    crouch = _bump(t, 0.05, 0.45) + _bump(t, 0.7, 1.0)              # before take-off and after landing
    flight = (t > 0.45) & (t < 0.7)
    u = np.clip((t - 0.45) / 0.25, 0, 1)
    lift = np.where(flight, 4 * JUMP_HEIGHT * u * (1 - u), 0.0)
    hip = 45 * crouch + 10 * flight
    knee = 75 * crouch + 20 * flight
    p = _Pose(n)
    z = _legs(p, hip, knee, hip, knee)
    swing = 60 * _bump(t, 0.3, 0.7) - 30 * crouch                      # arms back in the crouch, up in flight
    _arms(p, swing, np.full(n, 20.0), swing, np.full(n, 20.0))
    p.apply("LowerBack", _rot("x", 25 * crouch))
    root = np.stack([np.zeros(n), np.zeros(n), z + lift], axis=1)
    return _motion("jump", fps, p, root)


def kick(n_frames: int = 60, fps: float = 30.0) -> RigMotion:
    """Front kicks with the right leg (cycle 1.5 s): chamber the knee, snap the shin out, retract; the
    left leg stands slightly bent, fists in guard."""
    n = n_frames
    t = (np.arange(n) / fps) % 1.5 / 1.5
    up = _bump(t, 0.1, 0.9)                                          # thigh raise
    snap = _bump(t, 0.35, 0.65)                                      # shin extension at the top
    hip_r = 75 * up
    knee_r = 95 * up - 85 * snap
    p = _Pose(n)
    z = _legs(p, np.full(n, 8.0), np.full(n, 15.0), hip_r, np.maximum(knee_r, 3.0))
    _arms(p, np.full(n, 45.0), np.full(n, 100.0), np.full(n, 45.0) - 20 * up, np.full(n, 100.0),
          down_l=np.full(n, 40.0), down_r=np.full(n, 40.0))
    p.apply("LowerBack", _rot("x", -12 * up))                        # lean back to balance
    root = np.stack([np.zeros(n), np.zeros(n), z], axis=1)
    return _motion("kick", fps, p, root)


def squat(n_frames: int = 60, fps: float = 30.0) -> RigMotion:
    """Deep squats (cycle 2 s): hips back and down, knees forward, torso leaning, arms reaching forward."""
    n = n_frames
    s = _bump((np.arange(n) / fps) % 2.0, 0.0, 2.0)
    p = _Pose(n)
    z = _legs(p, 90 * s, 110 * s, 90 * s, 110 * s)
    p.apply("LowerBack", _rot("x", 30 * s))
    _arms(p, 20 + 60 * s, np.full(n, 15.0), 20 + 60 * s, np.full(n, 15.0))
    root = np.stack([np.zeros(n), np.zeros(n), z], axis=1)
    return _motion("squat", fps, p, root)


def bend(n_frames: int = 60, fps: float = 30.0) -> RigMotion:
    """Bend forward from the waist to reach towards the floor and straighten up (cycle 2.5 s); the arms
    hang from the bending torso, the knees give a little."""
    n = n_frames
    s = _bump((np.arange(n) / fps) % 2.5, 0.0, 2.5)
    p = _Pose(n)
    z = _legs(p, 20 * s, 20 * s, 20 * s, 20 * s)
    p.apply("LowerBack", _rot("x", 45 * s))
    p.apply("Spine", _rot("x", 25 * s))
    p.apply("Spine1", _rot("x", 10 * s))
    _arms(p, 60 * s, np.full(n, 10.0), 60 * s, np.full(n, 10.0))     # arms stay hanging down
    root = np.stack([np.zeros(n), np.zeros(n), z], axis=1)
    return _motion("bend", fps, p, root)


def reach(n_frames: int = 60, fps: float = 30.0) -> RigMotion:
    """Reach forward and up with the right arm, then the left (cycle 2.4 s), turning and leaning into it."""
    n = n_frames
    t = (np.arange(n) / fps) % 2.4
    r, l = _bump(t, 0.0, 1.2), _bump(t, 1.2, 2.4)
    p = _Pose(n)
    z = _legs(p, 5 * (r + l), 8 * (r + l), 5 * (r + l), 8 * (r + l))
    _arms(p, 10 + 110 * l, 20 - 15 * l, 10 + 110 * r, 20 - 15 * r)
    p.apply("LowerBack", _rot("x", 12 * (r + l)))
    p.apply("Spine", _rot("z", 15 * (r - l)))                          # shoulder follows the reaching arm
    root = np.stack([np.zeros(n), np.zeros(n), z], axis=1)
    return _motion("reach", fps, p, root)


def wave(n_frames: int = 60, fps: float = 30.0) -> RigMotion:
    """Wave with the right hand: the upper arm raised sideways, the forearm swinging at 2 Hz."""
    n = n_frames
    t = np.arange(n) / fps
    up = _smooth(t / 0.5)                                            # raise the arm in the first 0.5 s
    osc = np.sin(2 * np.pi * 2.0 * t)
    p = _Pose(n)
    z = _legs(p, np.zeros(n), np.full(n, 3.0), np.zeros(n), np.full(n, 3.0))
    down_r = ARM_DOWN_DEG - up * (ARM_DOWN_DEG + 75.0) + 6 * up * osc  # upper arm ~75 deg above the A-pose
    _arms(p, np.zeros(n), np.full(n, 15.0), 15 * up, 20 + up * (70 + 25 * osc), down_r=down_r)
    root = np.stack([np.zeros(n), np.zeros(n), z], axis=1)
    return _motion("wave", fps, p, root)


#: Sitting down: seat (pelvis) height is where the thighs are level; hip and knee flexion when seated.
SIT_HIP_DEG, SIT_KNEE_DEG = 85.0, 90.0


def sit_down(n_frames: int = 60, fps: float = 30.0) -> RigMotion:
    """Sit down onto a chair-height seat over the first 60 % of the sequence and stay seated: hips and
    knees to ~90 degrees, the torso leaning forward while lowering, the hands moving to the thighs."""
    n = n_frames
    s = _smooth(np.arange(n) / max(n - 1, 1) / 0.6)
    lean = 25 * _bump(np.clip(np.arange(n) / max(n - 1, 1) / 0.6, 0, 1), 0.0, 1.0) + 5 * s
    p = _Pose(n)
    z = _legs(p, SIT_HIP_DEG * s, SIT_KNEE_DEG * s, SIT_HIP_DEG * s, SIT_KNEE_DEG * s)
    p.apply("LowerBack", _rot("x", lean))
    _arms(p, 45 * s, 10 + 50 * s, 45 * s, 10 + 50 * s)
    root = np.stack([np.zeros(n), np.zeros(n), z], axis=1)
    return _motion("sit_down", fps, p, root)


#: name -> generator(n_frames, fps)
BUILTIN: dict[str, Callable[[int, float], RigMotion]] = {
    "walk": walk, "walk_slow": walk_slow, "walk_fast": walk_fast, "walk_curve_left": walk_curve_left,
    "walk_curve_right": walk_curve_right, "jog": jog, "jog_slow": jog_slow, "jog_diagonal": jog_diagonal,
    "run": run, "turn": turn, "turn_right": turn_right, "jump": jump, "kick": kick, "squat": squat,
    "bend": bend, "reach": reach, "wave": wave, "box": box, "sit_down": sit_down, "arm_raise": arm_raise,
}
#: name -> family: the kind of motion, so a split can keep every kind in its train part (a seeded shuffle
#: of 20 names once sent all four running gaits to val and test, and the models never saw a run).
FAMILY: dict[str, str] = {
    **dict.fromkeys(("walk", "walk_slow", "walk_fast", "walk_curve_left", "walk_curve_right"), "walk"),
    **dict.fromkeys(("jog", "jog_slow", "jog_diagonal", "run"), "run"),
    **dict.fromkeys(("turn", "turn_right"), "turn"),
    **dict.fromkeys(("jump", "kick", "squat", "bend", "sit_down"), "legs"),
    **dict.fromkeys(("reach", "wave", "box", "arm_raise"), "arms"),
}
#: Motions that need longer than the default sequence to show what they are (a full turn; sitting down
#: and staying seated): their frame count is this times the default.
DURATION_FACTOR: dict[str, float] = {"turn": 1.5, "turn_right": 1.5, "sit_down": 1.5}


def builtin_n_frames(name: str, n: int) -> int:
    """Frame count of built-in motion ``name`` when the default sequence has ``n`` frames."""
    return int(n * DURATION_FACTOR.get(name, 1.0))


def make_motion(name: str, n_frames: int, fps: float) -> RigMotion:
    if name not in BUILTIN:
        raise KeyError(f"unknown builtin motion {name!r}; expected one of {', '.join(BUILTIN)}")
    return BUILTIN[name](n_frames, fps)


def builtin_motions(fps: float = 30.0, seconds: float = 2.0) -> list[RigMotion]:
    """Every built-in motion, ``seconds`` long at ``fps`` (``DURATION_FACTOR`` times as long for some)."""
    n = max(int(round(seconds * fps)), 2)
    return [make_motion(k, builtin_n_frames(k, n), fps) for k in BUILTIN]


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
