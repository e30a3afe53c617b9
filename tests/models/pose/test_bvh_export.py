"""BVH export of motions on the 31-bone rig: read back by our own reader and by Blender."""

from __future__ import annotations

import numpy as np
import pytest

from datagen.mocap.bvh import load_bvh
from models.body.skeleton import BONE_INDEX, BONES, pose_skeleton
from models.pose.bvh_export import M_BVH, write_bvh


def _known_motion(base_skeleton):
    from datagen.mocap.motions import builtin_motions

    heads, tails = base_skeleton
    m = {m.name: m for m in builtin_motions()}["turn"]
    root = m.root_position + np.array([0.3, -0.2, 0.0])
    return heads, tails, m.rotations, root, m.fps


def _positions_from_file(bvh, scale=1.0):
    """Our reader's forward kinematics, back in our axes (metres): (F, 31, 3) heads, (F, 3) head top."""
    G, P = bvh.forward_kinematics()
    order = [bvh.index(b) for b in BONES]
    heads = P[:, order] @ M_BVH.T / scale
    h = bvh.index("Head")
    top = (P[:, h] + np.einsum("fij,j->fi", G[:, h], bvh.end_sites[h])) @ M_BVH.T / scale
    return heads, top


@pytest.mark.parametrize("scale", [1.0, 100.0])
def test_round_trip_gives_the_same_joint_positions(base_skeleton, tmp_path, scale):
    heads, tails, R, root, fps = _known_motion(base_skeleton)
    path = write_bvh(tmp_path / "m.bvh", heads, tails, R, root, fps, scale=scale)
    bvh = load_bvh(path)
    assert bvh.joints[0] == "Hips" and sorted(bvh.joints) == sorted(BONES)
    assert bvh.n_frames == len(R) and abs(bvh.fps - fps) < 1e-6
    got_heads, got_top = _positions_from_file(bvh, scale)
    want_heads, want_tails = pose_skeleton(heads, tails, R, root)
    assert np.abs(got_heads - want_heads).max() < 1e-4
    assert np.abs(got_top - want_tails[:, BONE_INDEX["Head"]]).max() < 1e-4
    # the motion really moves (a round trip of a still pose would prove little)
    assert np.ptp(want_heads[:, BONE_INDEX["LeftHand"]], axis=0).max() > 0.2


def test_euler_channels_are_continuous(base_skeleton, tmp_path):
    """A full turn about the vertical: no channel jumps by ~360 degrees between frames."""
    from scipy.spatial.transform import Rotation

    heads, tails = base_skeleton
    F = 60
    R = np.tile(np.eye(3), (F, len(BONES), 1, 1))
    R[:, 0] = Rotation.from_euler("z", np.linspace(0, 2 * np.pi, F)[:, None]).as_matrix()
    bvh = load_bvh(write_bvh(tmp_path / "turn.bvh", heads, tails, R, np.zeros((F, 3)) + heads[0], 30.0))
    assert np.abs(np.diff(bvh.frames, axis=0)).max() < 10.0


def test_bad_input_is_refused(base_skeleton, tmp_path):
    heads, tails = base_skeleton
    R = np.tile(np.eye(3), (2, len(BONES), 1, 1))
    R[1, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        write_bvh(tmp_path / "x.bvh", heads, tails, R, np.zeros((2, 3)), 30.0)
    with pytest.raises(ValueError, match="root positions"):
        write_bvh(tmp_path / "x.bvh", heads, tails, R[:1], np.zeros((2, 3)), 30.0)
    assert not (tmp_path / "x.bvh").exists()


@pytest.mark.blender
def test_blender_imports_the_bvh(base_skeleton, tmp_path):
    """Blender's own importer (default axes) puts every bone head where our forward kinematics does."""
    bpy = pytest.importorskip("bpy")
    heads, tails, R, root, fps = _known_motion(base_skeleton)
    path = write_bvh(tmp_path / "m.bvh", heads, tails, R, root, fps)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_anim.bvh(filepath=str(path), global_scale=1.0, frame_start=1, use_fps_scale=False,
                            update_scene_fps=True, update_scene_duration=True, rotate_mode="NATIVE")
    arm = next(o for o in bpy.context.scene.objects if o.type == "ARMATURE")
    assert {b.name for b in arm.pose.bones} == set(BONES)
    want_heads, _ = pose_skeleton(heads, tails, R, root)
    scene = bpy.context.scene
    worst = 0.0
    for f in (0, 17, 45, len(R) - 1):
        scene.frame_set(f + 1)
        for b in BONES:
            got = np.array(arm.matrix_world @ arm.pose.bones[b].head)
            worst = max(worst, float(np.abs(got - want_heads[f, BONE_INDEX[b]]).max()))
    assert worst < 1e-4, worst
