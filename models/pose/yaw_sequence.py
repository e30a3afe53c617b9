"""Front/back flips of the predicted yaw resolved along a sequence: a person cannot turn 180 deg in a blink.

A near-symmetric hull gives the cylindrical descriptor little to tell front from back, so the regressor
is sometimes right up to 180 degrees, and in a motion it never saw (the built-in `kick`, held out) it
flips on every other frame. One frame alone cannot settle it (part-classifier confidence did not:
``models.pose.yaw_hypotheses``); a sequence can. Each frame's yaw is either the regressor's or its flip; the
choice for the whole sequence is the Viterbi path of a two-state chain whose cost is ``flip_cost`` per
flipped frame plus ``jump_cost`` per pair of consecutive frames whose yaws differ by more than a person
turns in their time gap (``max_turn_deg_s`` x gap + ``tolerance_deg`` for the regressor's own noise).
So the frames that agree with each other win, and the majority decides which way is front; a real turn
slower than ``max_turn_deg_s`` is never undone, and frames further apart than a half-turn at that rate
are not linked at all.

Measured (``hullforge evaluate``, rows ``pred+seq``; see the README): a fresh clone's default
test split yaw error 17.5 -> 5.9 deg (the kick's 64-76 -> 9-17 deg); the CMU default test split unchanged
(its three frames per sequence are mostly seconds apart). 120 deg/s is a brisk walking turn; pirouettes
and cartwheels turn faster, and there a flip and a turn look alike: set ``max_turn_deg_s`` higher or
0 (off).
"""

from __future__ import annotations

import numpy as np

from models.pose import DEFAULT_MAX_TURN_DEG_S

__all__ = ["DEFAULT_MAX_TURN_DEG_S", "DEFAULT_TOLERANCE_DEG", "resolve_flips"]

DEFAULT_TOLERANCE_DEG = 20.0


def _wrap(a):
    return np.mod(np.asarray(a, dtype=np.float64) + np.pi, 2 * np.pi) - np.pi


def resolve_flips(yaws, times, max_turn_deg_s: float = DEFAULT_MAX_TURN_DEG_S,
                  tolerance_deg: float = DEFAULT_TOLERANCE_DEG, flip_cost: float = 1.0,
                  jump_cost: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """(yaws with the chosen frames turned by 180 deg and wrapped, (N,) bool: which were flipped).

    yaws: (N,) radians, one sequence's frames in time order; times: (N,) seconds (increasing).
    ``max_turn_deg_s <= 0`` changes nothing.
    """
    y = np.asarray(yaws, dtype=np.float64).ravel()
    t = np.asarray(times, dtype=np.float64).ravel()
    if t.shape != y.shape:
        raise ValueError(f"resolve_flips: {len(y)} yaws but {len(t)} times")
    if not (np.all(np.isfinite(y)) and np.all(np.isfinite(t))):
        raise ValueError("resolve_flips: yaws and times must be finite")
    if len(y) > 1 and np.any(np.diff(t) < 0):
        raise ValueError("resolve_flips: times must not decrease (frames in time order)")
    flipped = np.zeros(len(y), dtype=bool)
    if len(y) < 2 or max_turn_deg_s <= 0:
        return y.copy(), flipped
    states = np.stack([y, _wrap(y + np.pi)], axis=1)              # (N, 2): as predicted, flipped
    unary = np.array([0.0, float(flip_cost)])
    cost = unary.copy()
    back = np.zeros((len(y), 2), dtype=np.int64)
    for i in range(1, len(y)):
        allowed = np.radians(max_turn_deg_s) * (t[i] - t[i - 1]) + np.radians(tolerance_deg)
        jump = np.abs(_wrap(states[i][None, :] - states[i - 1][:, None]))   # [previous state, this state]
        total = cost[:, None] + float(jump_cost) * (jump > allowed)
        back[i] = np.argmin(total, axis=0)                        # ties: the previous frame as predicted
        cost = total[back[i], [0, 1]] + unary
    s = int(np.argmin(cost))
    for i in range(len(y) - 1, -1, -1):
        flipped[i] = s == 1
        s = int(back[i, s])
    return np.where(flipped, states[:, 1], y), flipped
