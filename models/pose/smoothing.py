"""Temporal smoothing of an estimated motion (off by default) and the jitter metric it is judged by.

Filter: a zero-phase Savitzky-Golay filter (``scipy.signal.savgol_filter``: a least-squares polynomial
of order ``order`` over a centred window of ``window`` frames). Why this one: offline sequences are
available whole, so a centred (non-causal) filter adds no lag, and a local polynomial keeps motions up
to that order exactly (a constant velocity walk is not flattened), unlike a moving average. A causal
alternative for live use would be the one-euro filter; not needed here.

What is smoothed: the motion, not the joints independently — the root position directly and each
bone's local rotation as a unit quaternion (signs made continuous first, renormalised after; accurate
while a bone turns little within one window, which holds at capture frame rates). The joints are then
the forward kinematics of the smoothed motion, so bone lengths stay those of the fitted skeleton and
the BVH and the joints agree.
"""

from __future__ import annotations

import numpy as np

DEFAULT_WINDOW = 7
DEFAULT_ORDER = 2


def jitter(joints, fps: float | None = None) -> float:
    """Mean frame-to-frame acceleration: mean over frames and joints of |x[t+1] - 2 x[t] + x[t-1]|.

    joints (F, J, 3) metres. Returns metres per frame^2, or m/s^2 when ``fps`` is given; 0 for F < 3.
    """
    J = np.asarray(joints, dtype=np.float64)
    if len(J) < 3:
        return 0.0
    acc = np.linalg.norm(J[2:] - 2 * J[1:-1] + J[:-2], axis=-1).mean()
    return float(acc * fps**2) if fps else float(acc)


def _window(n: int, window: int, order: int) -> tuple[int, int] | None:
    w = min(int(window), n if n % 2 else n - 1)
    if w < 3:
        return None
    return w, min(int(order), w - 1)


def savgol(x, window: int = DEFAULT_WINDOW, order: int = DEFAULT_ORDER) -> np.ndarray:
    """Zero-phase Savitzky-Golay along axis 0 (frames); a window longer than the sequence is shortened
    to the longest odd one that fits; fewer than 3 frames are returned unchanged."""
    from scipy.signal import savgol_filter

    x = np.asarray(x, dtype=np.float64)
    if int(window) < 3 or int(window) % 2 == 0 or int(order) < 0 or int(order) >= int(window):
        raise ValueError(f"smoothing: window must be odd and >= 3 and order < window, got window={window}, "
                         f"order={order}")
    wo = _window(len(x), window, order)
    if wo is None:
        return x.copy()
    return savgol_filter(x, wo[0], wo[1], axis=0, mode="interp")


def smooth_rotations(rotations, window: int = DEFAULT_WINDOW, order: int = DEFAULT_ORDER) -> np.ndarray:
    """(F, ..., 3, 3) rotations smoothed along frames (quaternion Savitzky-Golay, see module docstring)."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(rotations, dtype=np.float64)
    shape = R.shape
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat().reshape(shape[:-2] + (4,))
    for t in range(1, len(q)):                                  # continuous signs (q and -q are one rotation)
        flip = np.sum(q[t] * q[t - 1], axis=-1) < 0
        q[t][flip] *= -1
    qs = savgol(q, window, order)
    qs /= np.linalg.norm(qs, axis=-1, keepdims=True)
    return Rotation.from_quat(qs.reshape(-1, 4)).as_matrix().reshape(shape)


def smooth_motion(rest_heads, rest_tails, rotations, root, window: int = DEFAULT_WINDOW,
                  order: int = DEFAULT_ORDER):
    """(rotations, root, joints (F, 17, 3)) of the smoothed motion on the given rest skeleton."""
    from models.body.skeleton import h36m_from_bones, pose_skeleton

    R = smooth_rotations(rotations, window, order)
    r = savgol(root, window, order)
    heads, tails = pose_skeleton(rest_heads, rest_tails, R, r)
    return R, r, h36m_from_bones(heads, tails)
