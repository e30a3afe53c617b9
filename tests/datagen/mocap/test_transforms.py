"""Mirror, yaw and start offset of whole motions (datagen.mocap.transforms), posed on the rig."""

import numpy as np
import pytest

from datagen.mocap import motions
from datagen.mocap.transforms import MIRROR_INDEX, mirror_motion, place_motion
from models.body import skeleton as sk
from models.body.rotations import yaw_matrix
from tests.shared_paths import SHARED, requires_shared

B = sk.BONE_INDEX


@pytest.fixture(scope="module")
def rest(base_skeleton):
    return base_skeleton


@pytest.fixture(scope="module")
def symmetric(rest):
    """The base skeleton made exactly left/right symmetric (left side reflected onto the right)."""
    H, T = (np.array(a, float) for a in rest)
    flip = np.array([-1.0, 1.0, 1.0])
    for i, b in enumerate(sk.BONES):
        if b.startswith(("Right", "R")) and sk.mirror_name(b) != b:
            H[i], T[i] = H[MIRROR_INDEX[i]] * flip, T[MIRROR_INDEX[i]] * flip
        elif sk.mirror_name(b) == b:
            H[i, 0] = T[i, 0] = 0.0
    return H, T


@pytest.fixture(scope="module")
def motion():
    """A built-in motion that is not left/right symmetric, moved off the x = 0 plane."""
    m = motions.make_motion("box", 30, 30.0)
    return place_motion(m, yaw=0.4, offset=(0.7, -0.3))


def _mirrored_joints(heads, tails):
    """Reflect posed joints through x = 0 and swap each bone with its mirror."""
    flip = np.array([-1.0, 1.0, 1.0])
    return heads[:, MIRROR_INDEX] * flip, tails[:, MIRROR_INDEX] * flip


def test_mirror_twice_is_identity(motion):
    mm = mirror_motion(mirror_motion(motion))
    np.testing.assert_allclose(mm.rotations, motion.rotations, atol=1e-12)
    np.testing.assert_allclose(mm.root_position, motion.root_position, atol=1e-12)
    assert mm.name == motion.name and not mm.info["mirrored"]
    once = mirror_motion(motion)
    assert once.name == "box_mirror" and once.info["mirrored"]
    assert not np.allclose(once.rotations, motion.rotations)                        # it did something
    RtR = np.einsum("fbji,fbjk->fbik", once.rotations, once.rotations)
    np.testing.assert_allclose(RtR, np.broadcast_to(np.eye(3), RtR.shape), atol=1e-12)
    assert np.all(np.linalg.det(once.rotations) > 0)                                # proper rotations


def test_mirror_poses_the_mirrored_joints(motion, symmetric, rest):
    H, T = symmetric
    h, t = sk.pose_skeleton(H, T, motion.rotations, motion.root_position)
    m = mirror_motion(motion)
    hm, tm = sk.pose_skeleton(H, T, m.rotations, m.root_position)
    eh, et = _mirrored_joints(h, t)
    np.testing.assert_allclose(hm, eh, atol=1e-12)
    np.testing.assert_allclose(tm, et, atol=1e-12)
    # on the real (slightly asymmetric) rig: equal up to the rig's asymmetry (a few mm)
    H, T = rest
    h, t = sk.pose_skeleton(H, T, motion.rotations, motion.root_position)
    hm, _ = sk.pose_skeleton(H, T, m.rotations, m.root_position)
    assert np.abs(hm - _mirrored_joints(h, t)[0]).max() < 0.02


@requires_shared("mocap/cmu/mb_modified")
def test_mirror_of_a_capture(rest):
    """A real walk: the mirrored copy walks the mirrored path and its left foot does the right foot's steps."""
    from datagen.mocap.bvh import load_bvh
    from datagen.mocap.retarget import retarget

    H, T = rest
    r = retarget(load_bvh(SHARED / "mocap/cmu/mb_modified/02_01.bvh", max_frames=240), H, T)
    m = mirror_motion(r)
    h, t = sk.pose_skeleton(H, T, r.rotations, r.root_position)
    hm, tm = sk.pose_skeleton(H, T, m.rotations, m.root_position)
    np.testing.assert_allclose(hm[:, 0], h[:, 0] * [-1, 1, 1], atol=1e-12)
    assert np.abs(hm[:, B["LeftFoot"], 2] - h[:, B["RightFoot"], 2]).max() < 0.02
    assert np.abs(hm - _mirrored_joints(h, t)[0]).max() < 0.03


def test_yaw_about_start_and_offset(rest):
    H, T = rest
    m = motions.make_motion("walk", 40, 30.0)
    h, t = sk.pose_skeleton(H, T, m.rotations, m.root_position)
    yaw = np.radians(90.0)
    p = place_motion(m, yaw=yaw, offset=(1.0, 2.0))
    hp, tp = sk.pose_skeleton(H, T, p.rotations, p.root_position)
    pivot = m.root_position[0] * [1, 1, 0]
    Q = yaw_matrix(yaw)
    np.testing.assert_allclose(hp, (h - pivot) @ Q.T + pivot + [1.0, 2.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(tp, (t - pivot) @ Q.T + pivot + [1.0, 2.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(p.root_position[0, :2], m.root_position[0, :2] + [1.0, 2.0], atol=1e-12)
    # the walk went along -Y; turned by +90 deg (counter-clockwise from above) it goes along +X
    travel = p.root_position[-1] - p.root_position[0]
    assert travel[0] > 1.0 and abs(travel[1]) < 1e-9
    np.testing.assert_allclose(p.rotations[:, 1:], m.rotations[:, 1:])            # only the root turns
    np.testing.assert_allclose(p.root_position[:, 2], m.root_position[:, 2])        # heights kept


def test_yaw_drift_per_frame_and_errors():
    m = motions.make_motion("box", 20, 30.0)
    drift = np.linspace(0.0, np.pi / 2, 20)
    p = place_motion(m, yaw=drift)
    np.testing.assert_allclose(p.rotations[:, 0], np.stack([yaw_matrix(a) for a in drift]) @ m.rotations[:, 0])
    np.testing.assert_allclose(place_motion(m, yaw=np.zeros(20)).rotations, m.rotations)
    with pytest.raises(ValueError, match=r"box: yaw: expected a scalar or \(20,\)"):
        place_motion(m, yaw=np.zeros(7))
    with pytest.raises(ValueError, match="box: offset: expected"):
        place_motion(m, offset=(1.0,))
    p3 = place_motion(m, offset=(0.0, 0.0, 0.5))
    np.testing.assert_allclose(p3.root_position[:, 2], m.root_position[:, 2] + 0.5)
