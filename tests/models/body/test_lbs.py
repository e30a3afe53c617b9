import numpy as np
from scipy.spatial.transform import Rotation

from models.body.skeleton import BONE_INDEX, BONES, pose_skeleton, skin


def _rest(body_model):
    v = body_model.vertices()
    h, t = body_model.bones()
    return v, h, t


def test_identity_gives_rest(body_model):
    v, h, t = _rest(body_model)
    rot = np.tile(np.eye(3), (len(BONES), 1, 1))
    out = skin(v, h, body_model.weights_idx, body_model.weights_val, rot, h[0])
    assert np.abs(out - v).max() < 1e-12
    ph, pt = pose_skeleton(h, t, rot, h[0])
    assert np.abs(ph - h).max() < 1e-12 and np.abs(pt - t).max() < 1e-12


def test_elbow_moves_only_forearm_and_hand(body_model):
    v, h, _ = _rest(body_model)
    rot = np.tile(np.eye(3), (len(BONES), 1, 1))
    rot[BONE_INDEX["LeftForeArm"]] = Rotation.from_euler("y", 60, degrees=True).as_matrix()
    out = skin(v, h, body_model.weights_idx, body_model.weights_val, rot, h[0])
    moved = np.linalg.norm(out - v, axis=1) > 1e-9
    below = {BONE_INDEX[b] for b in ("LeftForeArm", "LeftHand", "LeftFingerBase", "LeftHandFinger1", "LThumb")}
    w_below = np.zeros(len(v))
    for k in range(body_model.weights_idx.shape[1]):
        w_below += np.where(np.isin(body_model.weights_idx[:, k], list(below)), body_model.weights_val[:, k], 0)
    assert np.array_equal(moved, w_below > 0)
    assert moved.sum() > 500


def test_known_rotation_moves_known_vertex(body_model):
    v, h, _ = _rest(body_model)
    wi, wv = body_model.weights_idx, body_model.weights_val
    rot = np.tile(np.eye(3), (len(BONES), 1, 1))
    R = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    rot[0] = R  # the whole body turns rigidly about the root and moves
    root = h[0] + np.array([0.5, -0.25, 0.0])
    out = skin(v, h, wi, wv, rot, root)
    assert np.abs(out - ((v - h[0]) @ R.T + root)).max() < 1e-9
    # a vertex weighted only to the forearm turns about the elbow
    fore = BONE_INDEX["LeftForeArm"]
    i = int(np.flatnonzero((wi[:, 0] == fore) & (wv[:, 0] > 0.999))[0])
    rot = np.tile(np.eye(3), (len(BONES), 1, 1))
    rot[fore] = Rotation.from_euler("x", -90, degrees=True).as_matrix()
    out = skin(v, h, wi, wv, rot, h[0])
    expected = rot[fore] @ (v[i] - h[fore]) + h[fore]
    assert np.abs(out[i] - expected).max() < 1e-6
    assert np.linalg.norm(out[i] - v[i]) > 0.05
