"""Blender skinning agrees with the numpy reference LBS; memory stays flat; reset leaves nothing behind."""

import numpy as np
import pytest

pytest.importorskip("bpy")
pytestmark = pytest.mark.blender

from datagen.blender import scene as bs  # noqa: E402
from datagen.body import assets  # noqa: E402
from datagen.body import makehuman as mh  # noqa: E402
from models.body import skeleton as sk  # noqa: E402
from tests.shared_paths import SHARED, requires_shared  # noqa: E402


def random_rotations(rng, n_bones=31, max_deg=60.0):
    """(n_bones, 3, 3) rotations about random axes by angles uniform in [0, max_deg] degrees."""
    from scipy.spatial.transform import Rotation

    axis = rng.normal(size=(n_bones, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    ang = np.radians(rng.uniform(0, max_deg, size=(n_bones, 1)))
    return Rotation.from_rotvec(axis * ang).as_matrix()


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS in /proc/self/status")


@pytest.fixture(scope="module")
def base():
    root = assets.mpfb2_dir()
    mesh = mh.load_base_mesh(root)
    rig = mh.load_rig(root)
    heads, tails = mh.joints_from_vertices(rig, mesh.vertices)
    wi, wv = mh.load_weights(root)
    return dict(rest_vertices=mesh.vertices[: mh.N_BODY], faces=mesh.faces, rest_heads=heads,
                rest_tails=tails, rolls=rig.roll, weights_idx=wi, weights_val=wv)


@pytest.fixture()
def body(base):
    bs.reset()
    b = bs.build_body(**base)
    yield b
    bs.reset()


def test_pose_matches_reference_lbs(body, base):
    rng = np.random.default_rng(7)
    worst_v = worst_h = 0.0
    for _ in range(5):
        R = random_rotations(rng)
        root = base["rest_heads"][0] + rng.uniform(-1.0, 1.0, size=3)
        verts, heads = body.pose(R, root)
        ref = sk.skin(base["rest_vertices"], base["rest_heads"], base["weights_idx"], base["weights_val"],
                      R, root)
        ref_heads, _ = sk.pose_skeleton(base["rest_heads"], base["rest_tails"], R, root)
        worst_v = max(worst_v, np.abs(verts - ref).max())
        worst_h = max(worst_h, np.abs(heads - ref_heads).max())
    assert verts.shape == (mh.N_BODY, 3)
    assert worst_v < 1e-3, f"vertices differ by {worst_v * 1e3:.4f} mm"
    assert worst_h < 1e-3, f"joint heads differ by {worst_h * 1e3:.4f} mm"


@requires_shared("mocap/cmu")
@pytest.mark.parametrize("rel", ["mb_verbatim/01_01.bvh", "mb_converted_from_amc/13_17.bvh",
                                 "daz_verbatim/05_01.bvh", "amc2bvh_raw_verbatim/16_01.bvh"])
def test_pose_matches_reference_lbs_on_cmu_frames(body, base, rel):
    from datagen.mocap import bvh, retarget

    motion = retarget.retarget(bvh.load_bvh(SHARED / "mocap" / "cmu" / rel, max_frames=400),
                               base["rest_heads"], base["rest_tails"])
    worst = 0.0
    for f in np.linspace(0, motion.n_frames - 1, 8).astype(int):
        R, root = motion.rotations[f], motion.root_position[f]
        verts, _ = body.pose(R, root)
        ref = sk.skin(base["rest_vertices"], base["rest_heads"], base["weights_idx"], base["weights_val"],
                      R, root)
        worst = max(worst, np.abs(verts - ref).max())
    assert worst < 1e-3, f"{rel}: Blender and the numpy LBS differ by {worst * 1e3:.4f} mm"


def test_keyframed_action_matches_direct_pose(body):
    rng = np.random.default_rng(5)
    R = np.stack([random_rotations(rng) for _ in range(4)])
    root = body.rest_heads[0] + rng.uniform(-0.5, 0.5, size=(4, 3))
    assert body.animate(R, root) == 4
    keyed = [body.frame(f + 1)[0] for f in range(4)]
    for f in (2, 0, 3, 1):  # direct posing drops the action; order must not matter
        direct, _ = body.pose(R[f], root[f])
        assert np.abs(keyed[f] - direct).max() < 1e-5


def test_rest_pose_is_identity(body, base):
    body.rest_pose()
    verts, _ = body._read()
    assert np.abs(verts - base["rest_vertices"]).max() < 1e-5


def test_memory_flat_over_many_frames(body):
    rng = np.random.default_rng(1)
    poses = [random_rotations(rng) for _ in range(10)]
    for i in range(20):  # warm-up: first evaluations allocate caches
        body.pose(poses[i % 10], np.zeros(3))
    before = rss_mb()
    for i in range(200):
        body.pose(poses[i % 10], rng.uniform(-1, 1, 3))
    growth = rss_mb() - before
    assert growth < 10.0, f"RSS grew by {growth:.1f} MB over 200 posed frames"


def test_reset_leaves_no_data(base):
    import bpy

    bs.reset()
    for _ in range(2):
        bs.build_body(**base)
        bs.reset()
        assert len(bpy.data.meshes) == 0
        assert len(bpy.data.armatures) == 0
        assert len(bpy.data.objects) == 0


def test_bad_rotations_shape(body):
    with pytest.raises(ValueError, match="rotations"):
        body.pose(np.eye(3), np.zeros(3))
