"""Sequence front/back resolution of the predicted yaw (models.pose.yaw_sequence)."""

import numpy as np
import pytest

from models.pose.yaw_sequence import resolve_flips


def _wrap(a):
    return np.mod(a + np.pi, 2 * np.pi) - np.pi


def _err_deg(a, b):
    return np.degrees(np.abs(_wrap(np.asarray(a) - np.asarray(b))))


def test_minority_flips_are_undone():
    rng = np.random.default_rng(0)
    t = np.arange(13) * 0.9
    truth = _wrap(np.radians(140.0) + np.radians(8.0) * t)              # a slow drift
    pred = truth + np.radians(rng.normal(0, 5, len(t)))
    flips = np.zeros(len(t), bool)
    flips[[0, 2, 5, 7, 10, 12]] = True                                   # 6 of 13, the first among them
    pred = _wrap(pred + np.pi * flips)
    out, flipped = resolve_flips(pred, t)
    assert np.array_equal(flipped, flips)
    assert _err_deg(out, truth).max() < 20
    assert _err_deg(pred, truth).mean() > 60


def test_real_turns_and_distant_frames_are_kept():
    t = np.arange(20) * 0.5
    turning = _wrap(np.radians(90.0) * t)                                # 90 deg/s, under the 120 deg/s limit
    out, flipped = resolve_flips(turning, t)
    assert not flipped.any() and np.array_equal(out, turning)
    far = np.array([0.0, 5.0, 10.0])                                     # a half-turn fits in each gap: unlinked
    y = np.radians([10.0, -170.0, 10.0])
    out, flipped = resolve_flips(y, far)
    assert not flipped.any()
    out, flipped = resolve_flips(y, far / 10)                            # 0.5 s apart: the middle one is a flip
    assert flipped.tolist() == [False, True, False] and _err_deg(out, np.radians(10.0)).max() < 1e-9


def test_the_majority_decides_which_way_is_front():
    """Consistency, not truth: when most frames are flipped the whole sequence ends up turned round."""
    t = np.arange(5) * 0.2
    truth = np.zeros(5)
    pred = np.array([np.pi, np.pi, 0.0, np.pi, 0.0])
    out, flipped = resolve_flips(pred, t)
    assert flipped.tolist() == [False, False, True, False, True]
    assert np.allclose(_err_deg(out, truth), 180.0)


def test_off_and_bad_input():
    y, t = np.array([0.0, np.pi, 0.0]), np.array([0.0, 0.1, 0.2])
    out, flipped = resolve_flips(y, t, max_turn_deg_s=0)
    assert not flipped.any() and np.array_equal(out, y)
    assert resolve_flips([0.3], [0.0])[0].tolist() == [0.3]
    with pytest.raises(ValueError, match="2 times"):
        resolve_flips(y, t[:2])
    with pytest.raises(ValueError, match="time order"):
        resolve_flips(y, t[::-1])
    with pytest.raises(ValueError, match="finite"):
        resolve_flips([0.0, np.nan], [0.0, 1.0])
