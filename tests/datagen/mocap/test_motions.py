"""Built-in procedural motions posed on the base-mesh rest skeleton, and the motion-source registry."""

import shutil

import numpy as np
import pytest

from datagen.mocap import motions
from models.body import skeleton as sk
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


#: Motions where the whole body leaves the standing height on purpose (flight, squatting, sitting).
NOT_STANDING = {"jump", "squat", "sit_down"}
#: name -> (travel (x, y) metres over the default 2 s (None: in place), heading change degrees).
TRAVEL = {"walk": ((0, -2.6), 0), "walk_slow": ((0, -1.6), 0), "walk_fast": ((0, -3.6), 0),
          "jog": ((0, -5.2), 0), "jog_slow": ((0, -3.8), 0), "run": ((0, -6.8), 0),
          "jog_diagonal": ((-3.25, -3.25), 0), "walk_curve_left": (None, 90), "walk_curve_right": (None, -90),
          "turn": ((0, 0), 360), "turn_right": ((0, 0), -360)}


def _heading(heads):
    """(F,) unwrapped degrees: the direction the pelvis faces (normal to the hip axis, in the floor plane)."""
    axis = heads[:, B["LeftUpLeg"]] - heads[:, B["RightUpLeg"]]
    return np.degrees(np.unwrap(np.arctan2(axis[:, 1], axis[:, 0])))


def test_library_shapes():
    ms = motions.builtin_motions(fps=25.0, seconds=1.0)
    assert [m.name for m in ms] == list(motions.BUILTIN) and len(ms) >= 12
    for kind in ("walk", "jog", "run", "turn", "turn_right", "jump", "kick", "squat", "reach", "bend",
                 "wave", "box", "sit_down"):
        assert kind in motions.BUILTIN
    for m in ms:
        assert m.synthetic and m.fps == 25.0 and m.scheme == "builtin"
        assert m.n_frames == motions.builtin_n_frames(m.name, 25)
        assert m.rotations.shape == (m.n_frames, 31, 3, 3) and m.root_position.shape == (m.n_frames, 3)
        RtR = np.einsum("fbji,fbjk->fbik", m.rotations, m.rotations)
        np.testing.assert_allclose(RtR, np.broadcast_to(np.eye(3), RtR.shape), atol=1e-9)
    assert motions.builtin_n_frames("turn", 60) == 90 and motions.builtin_n_frames("walk", 60) == 60
    assert motions.make_motion("walk", 7, 10.0).n_frames == 7
    with pytest.raises(KeyError, match="unknown builtin motion 'fly'"):
        motions.make_motion("fly", 10, 30.0)


def test_feet_on_floor_and_upright(posed):
    for name, (_m, heads, tails) in posed.items():
        pts = np.concatenate([heads, tails], 1)
        lowest = pts[..., 2].min(axis=1)
        assert lowest.min() > -0.03, (name, lowest.min())            # never far below the floor
        assert np.all(tails[:, B["Head"], 2] - heads[:, 0, 2] > (0.2 if name == "bend" else 0.5)), name
        if name == "jump":
            assert np.percentile(lowest, 40) < 0.05 and lowest.max() > 0.25, name   # stands, then flies
        else:
            assert lowest.max() < 0.08, (name, lowest.max())         # and never floating
        if name not in NOT_STANDING:
            assert 0.72 < heads[:, 0, 2].min() <= heads[:, 0, 2].max() < 1.0, name


def test_every_frame_inside_the_joint_limits(body_model):
    """The fit's data-derived limits (and its self-intersection term) accept every built-in frame."""
    from models.fit.skeleton_fit import FREE_BONES, SkeletonFitter, SkeletonPrior, params_from_pose

    h, t = body_model.bones()
    fitter = SkeletonFitter(SkeletonPrior.from_body(body_model), h, t)
    for m in motions.builtin_motions():
        for f in range(m.n_frames):
            pen = fitter.penalties(params_from_pose(m.rotations[f], m.root_position[f]))
            bad = [FREE_BONES[i] for i in np.flatnonzero(pen["limits"].max(1) > 1e-6)]
            assert not bad, (m.name, f, bad, pen["limits"].max())
            if f % 5 == 0:
                assert pen["intersection"].max() < 1e-3, (m.name, f)


def test_root_moves_and_turns_as_named(posed):
    for name, (_m, heads, _tails) in posed.items():
        travel = heads[-1, 0, :2] - heads[0, 0, :2]
        turned = _heading(heads)[-1] - _heading(heads)[0]
        want_travel, want_turn = TRAVEL.get(name, ((0, 0), 0))
        if want_travel is not None:
            np.testing.assert_allclose(travel, want_travel, atol=0.15, err_msg=name)
        assert turned == pytest.approx(want_turn, abs=6.0), (name, turned)
        # the body faces where it walks: heading (from the hips) within 10 deg of the travel direction
        if want_travel is not None and np.linalg.norm(want_travel) > 1:
            face = np.radians(_heading(heads)[0] - 90.0)            # hip axis +X <-> facing -Y
            d = np.array([np.cos(face), np.sin(face)])
            assert d @ travel / np.linalg.norm(travel) > np.cos(np.radians(10)), name
    for name, side in (("walk_curve_left", 1), ("walk_curve_right", -1)):
        _, heads, _ = posed[name]
        travel = heads[-1, 0, :2] - heads[0, 0, :2]
        assert travel[1] < -1.0 and np.sign(travel[0]) == side, (name, travel)   # curving to its left/right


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
    # the torso leans forward a little (the head ahead of the pelvis)
    assert np.mean(tails[:, B["Head"], 1] - heads[:, 0, 1]) < 0


def test_turn_box_arm_raise(posed):
    for name, sign in (("turn", 1), ("turn_right", -1)):
        m, heads, tails = posed[name]
        assert _heading(heads)[-1] - _heading(heads)[0] == pytest.approx(sign * 360.0, abs=1.0)
        assert np.ptp(heads[:, 0, :2], axis=0).max() < 1e-9                # in place
    m, heads, tails = posed["box"]
    fist = heads[:, B["LeftHand"]]
    assert fist[:, 2].min() > heads[:, B["LeftArm"], 2].min() - 0.15       # guard up near the shoulders
    reach = heads[:, B["LeftArm"], 1] - fist[:, 1]
    assert reach.max() - reach.min() > 0.15                             # punches extend forwards
    m, heads, tails = posed["arm_raise"]
    top = heads[:, B["LeftHand"], 2] - tails[:, B["Head"], 2]
    assert top[0] < -0.5 and top.max() > 0.0                            # from the sides to overhead


def test_one_shot_motions_do_what_they_say(posed):
    stand = posed["walk"][1][0, 0, 2]                                   # standing pelvis height (about)
    _, h, t = posed["jump"]
    assert h[:, 0, 2].max() > stand + 0.25 and h[:, 0, 2].min() < stand - 0.1      # flight and crouch
    assert np.ptp(h[:, 0, :2], axis=0).max() < 1e-9
    _, h, t = posed["kick"]
    assert h[:, B["RightFoot"], 2].max() > 0.45                          # the kicking foot rises high
    assert np.ptp(h[:, B["LeftFoot"], 2]) < 0.02                         # the stance foot stays put
    ext = h[:, B["RightFoot"], 1] - h[:, 0, 1]
    assert ext.min() < -0.6                                             # and snaps out forwards (-Y)
    _, h, t = posed["squat"]
    assert h[:, 0, 2].min() < 0.5 and np.ptp(h[:, B["LeftFoot"], 2]) < 0.05       # down, feet planted
    _, h, t = posed["sit_down"]
    assert 0.4 < h[-1, 0, 2] < 0.6 and np.ptp(h[-10:, 0, 2]) < 0.01     # seated and staying there
    thigh = h[-1, B["LeftLeg"]] - h[-1, B["LeftUpLeg"]]
    assert abs(thigh[2]) < 0.1 * np.linalg.norm(thigh)                  # thighs level on the seat
    _, h, t = posed["bend"]
    assert t[:, B["Head"], 2].min() < 1.25                               # the head goes down
    assert t[:, B["Head"], 2].max() > 1.5
    _, h, t = posed["reach"]
    fwd = h[:, B["RightArm"], 1] - h[:, B["RightHand"], 1]
    assert fwd.max() > 0.45 and h[:, B["RightHand"], 2].max() > h[:, B["RightArm"], 2].max()   # forward, up
    _, h, t = posed["wave"]
    hand = h[:, B["RightHand"]]
    assert np.all(hand[15:, 2] > h[15:, B["RightArm"], 2])               # the hand up above the shoulder
    assert np.ptp(hand[15:, 0]) > 0.08                                   # swinging side to side
    assert np.all(h[:, B["LeftHand"], 2] < h[:, B["LeftArm"], 2] - 0.3)  # the other arm hangs


def test_motion_source_builtin_and_errors(tmp_path):
    ms, errs = motions.motion_source("builtin", fps=30.0)
    assert len(ms) == len(motions.BUILTIN) and errs == []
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
