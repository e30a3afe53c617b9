"""PoseEstimator's compiled paths against its numpy reference paths, and the sequence warm start."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation


class _Oracle:
    """Part 'classifier' returning the probabilities set for the frame (the true labels, blurred)."""

    descriptor_config = {"n_samples": 600}

    def __init__(self):
        self.next = None

    def predict_proba(self, sc):
        assert len(sc) == len(self.next)
        return self.next


class _NoOrientation:
    def predict(self, cyl):
        raise AssertionError("orientation is given")


@pytest.fixture(scope="module")
def walk_frames(body_model):
    pytest.importorskip("pyrender")
    from datagen.frame.labels import label_voxels
    from datagen.mocap.motions import make_motion
    from datagen.render import make_renderer
    from models.body.skeleton import h36m_from_bones, pose_skeleton, skin
    from models.offline.camera_rigs import default_rig

    cams = default_rig(320, 240, f=280.0)
    rend = make_renderer("pyrender")
    h, t = body_model.bones()
    V = body_model.vertices()
    m = make_motion("walk", 6, 30.0)
    out = []
    for f in range(m.n_frames):
        R, root = m.rotations[f], m.root_position[f] * [0, 0, 1]
        verts = skin(V, h, body_model.weights_idx, body_model.weights_val, R, root)
        truth = h36m_from_bones(*pose_skeleton(h, t, R, root))
        out.append((rend.render(verts, body_model.faces, cams), R, verts, truth))
    rend.close()
    return cams, out, label_voxels


def _run(body_model, walk_frames, **kw):
    from models.descriptors.shape_context import sample_voxels
    from models.fit.skeleton_fit import SkeletonPrior
    from models.pose.estimator import PoseEstimator

    cams, frames, label_voxels = walk_frames
    oracle = _Oracle()
    est = PoseEstimator(_NoOrientation(), oracle, SkeletonPrior.from_body(body_model),
                        runtime={"voxel_size": 0.02}, subject_coeffs=np.zeros(body_model.n_components), **kw)
    rng = np.random.default_rng(0)
    out = []
    for masks, R, verts, _ in frames:
        hull = est.carve(masks, cams)
        idx = sample_voxels(len(hull), 600, rng)
        lab = label_voxels(hull.centres()[idx], verts, body_model.labels)
        oracle.next = 0.8 * np.eye(31)[lab] + 0.2 * rng.dirichlet(np.full(31, 0.1), size=len(idx))
        out.append(est.estimate_hull(hull, orientation=Rotation.from_matrix(R[0]).as_euler("xyz"), sample_index=idx))
    return out


def test_compiled_paths_give_the_reference_results(body_model, walk_frames):
    from models.fit.skeleton_fit import FitConfig

    plain = FitConfig(alpha_hull=0.0)
    fast = _run(body_model, walk_frames, fit_config=plain)
    ref = _run(body_model, walk_frames, reference=True, fit_config=plain)
    for a, b in zip(fast, ref, strict=True):
        assert np.array_equal(a.hull.ijk, b.hull.ijk)
        np.testing.assert_allclose(a.part_centres, b.part_centres, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.joints, b.joints, rtol=0, atol=1e-5)  # LM on 1e-9 m inputs
    # with the containment stage (buckets in the kernel, scipy's KD-tree on the reference path: the same
    # distances to 1e-12) the stage's 10 unconverged steps carry that to ~2e-5 m
    fast = _run(body_model, walk_frames)
    ref = _run(body_model, walk_frames, reference=True)
    assert any(len(r.fit.stage_costs) == 4 for r in fast)                 # the stage ran on some frames
    for a, b in zip(fast, ref, strict=True):
        assert len(a.fit.stage_costs) == len(b.fit.stage_costs)
        np.testing.assert_allclose(a.joints, b.joints, rtol=0, atol=1e-4)


def test_warm_start_tracks_the_sequence(body_model, walk_frames):
    from models.fit.skeleton_fit import FitConfig

    plain = FitConfig(alpha_hull=0.0)   # (stage counts below: without the containment stage, which may run)
    cold = _run(body_model, walk_frames, fit_config=plain)
    warm = _run(body_model, walk_frames, warm_start=True, fit_config=plain)
    np.testing.assert_allclose(warm[0].joints, cold[0].joints)  # the first frame has nothing to start from
    assert warm[1].fit.stage_costs != cold[1].fit.stage_costs  # later frames start from the previous one
    assert len(warm[1].fit.stage_costs) == 2 and len(cold[1].fit.stage_costs) == 3  # no root-only stage
    # Consecutive frames at 30 fps: tracking is about as accurate as estimating every frame alone.
    truth = [f[3] for f in walk_frames[1]]
    err_cold = np.mean([np.linalg.norm(c.joints - g, axis=1).mean() for c, g in zip(cold, truth, strict=True)])
    err_warm = np.mean([np.linalg.norm(w.joints - g, axis=1).mean() for w, g in zip(warm, truth, strict=True)])
    assert err_warm < err_cold + 0.01, (err_cold, err_warm)
