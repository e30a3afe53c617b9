"""Built-in procedural motions posed on the base-mesh rest skeleton, and the motion-source registry."""

import shutil

import numpy as np
import pytest

from datagen.mocap import motions
from models import skeleton as sk
from tests.shared_paths import SHARED, requires_shared

B = sk.BONE_INDEX


@pytest.fixture(scope="module")
def rest(base_skeleton):
    return base_skeleton


@pytest.fixture(scope="module")
def posed(rest):
    H, T = rest
    return {m.name: (m, *sk.pose_skeleton(H, T, m.rotations, m.root_position))
            for m in motions.builtin_motions(fps=30.0)}


def test_library_shapes():
    ms = motions.builtin_motions(fps=25.0, seconds=1.0)
    assert [m.name for m in ms] == ["walk", "jog", "box", "turn", "arm_raise"]
    for m in ms:
        assert m.synthetic and m.fps == 25.0 and m.scheme == "builtin"
        assert m.rotations.shape == (m.n_frames, 31, 3, 3) and m.root_position.shape == (m.n_frames, 3)
        RtR = np.einsum("fbji,fbjk->fbik", m.rotations, m.rotations)
        np.testing.assert_allclose(RtR, np.broadcast_to(np.eye(3), RtR.shape), atol=1e-9)
    assert motions.make_motion("walk", 7, 10.0).n_frames == 7
    with pytest.raises(KeyError, match="unknown builtin motion 'fly'"):
        motions.make_motion("fly", 10, 30.0)


def test_feet_on_floor_and_upright(posed):
    for name, (_m, heads, tails) in posed.items():
        pts = np.concatenate([heads, tails], 1)
        lowest = pts[..., 2].min(axis=1)
        assert lowest.min() > -0.03, (name, lowest.min())            # never far below the floor
        assert lowest.max() < 0.08, (name, lowest.max())             # and never floating
        assert np.all(tails[:, B["Head"], 2] - heads[:, 0, 2] > 0.6), name
        assert 0.75 < heads[:, 0, 2].min() <= heads[:, 0, 2].max() < 1.0, name


def test_walk_moves_forward_with_alternating_legs(posed):
    m, heads, tails = posed["walk"]
    travel = heads[-1, 0] - heads[0, 0]
    assert travel[1] < -2.0 and abs(travel[0]) < 1e-9                  # 2 s at 1.3 m/s along -Y
    toe = tails[:, B["LeftToeBase"]] - heads[:, B["LeftFoot"]]
    assert np.all(toe[:, 1] < 0)                                        # toes point forward (-Y)
    knee_fwd = heads[:, B["LeftLeg"], 1] - heads[:, B["LeftUpLeg"], 1]
    knee_fwd_r = heads[:, B["RightLeg"], 1] - heads[:, B["RightUpLeg"], 1]
    assert knee_fwd.min() < -0.1 and knee_fwd.max() > 0.1
    assert np.corrcoef(knee_fwd, knee_fwd_r)[0, 1] < -0.9                # legs in antiphase
    # arms hang near the sides: hands well below the shoulders, close to the body
    for hand, arm in (("LeftHand", "LeftArm"), ("RightHand", "RightArm")):
        drop = heads[:, B[arm], 2] - heads[:, B[hand], 2]
        assert drop.min() > 0.35
        assert np.abs(heads[:, B[hand], 0]).max() < 0.3


def test_turn_box_arm_raise(posed):
    m, heads, tails = posed["turn"]
    hip_axis = heads[:, B["LeftUpLeg"]] - heads[:, B["RightUpLeg"]]
    yaw = np.unwrap(np.arctan2(hip_axis[:, 1], hip_axis[:, 0]))
    assert np.degrees(yaw[-1] - yaw[0]) == pytest.approx(360.0, abs=1.0)
    assert np.ptp(heads[:, 0, :2], axis=0).max() < 1e-9                # in place
    m, heads, tails = posed["box"]
    fist = heads[:, B["LeftHand"]]
    assert fist[:, 2].min() > heads[:, B["LeftArm"], 2].min() - 0.15       # guard up near the shoulders
    reach = heads[:, B["LeftArm"], 1] - fist[:, 1]
    assert reach.max() - reach.min() > 0.15                             # punches extend forwards
    m, heads, tails = posed["arm_raise"]
    top = heads[:, B["LeftHand"], 2] - tails[:, B["Head"], 2]
    assert top[0] < -0.5 and top.max() > 0.0                            # from the sides to overhead


def test_motion_source_builtin_and_errors(tmp_path):
    ms, errs = motions.motion_source("builtin", fps=30.0)
    assert len(ms) == 5 and errs == []
    ms, errs = motions.motion_source(str(tmp_path / "nope"))
    assert ms == [] and "nope" in str(errs[0])


@requires_shared("mocap/cmu")
def test_motion_source_bvh_dir_reports_bad_files(tmp_path, rest):
    H, T = rest
    shutil.copy(SHARED / "mocap" / "cmu" / "mb_modified" / "02_01.bvh", tmp_path / "02_01.bvh")
    (tmp_path / "broken.bvh").write_text("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0\n")
    ms, errs = motions.motion_source(str(tmp_path), fps=30.0, rest_heads=H, rest_tails=T, max_frames=60)
    assert [m.name for m in ms] == ["02_01"] and not ms[0].synthetic and ms[0].fps == 30.0
    assert len(errs) == 1 and "broken.bvh:4" in str(errs[0])
