"""Voxel part labels: nearest posed mesh vertex (KD-tree)."""

import numpy as np
import pytest

from datagen.frame.labels import label_voxels


def test_nearest_vertex_label_hand_checked():
    verts = np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0]])
    labels = np.array([3, 7, 11])
    centres = np.array([[0.1, 0.1, 0.0], [0.9, -0.2, 0.3], [-0.1, 0.8, 0.0], [0.6, 0.0, 0.0]])
    lab, dist = label_voxels(centres, verts, labels, return_distance=True)
    assert lab.dtype == np.int8
    assert lab.tolist() == [3, 7, 11, 7]
    assert dist[3] == pytest.approx(0.4)


def test_matches_brute_force_on_random_points():
    rng = np.random.default_rng(0)
    verts = rng.normal(size=(500, 3))
    labels = rng.integers(0, 31, 500)
    centres = rng.normal(size=(2000, 3))
    brute = labels[np.argmin(((centres[:, None] - verts[None]) ** 2).sum(-1), axis=1)]
    assert np.array_equal(label_voxels(centres, verts, labels), brute)


def test_empty_hull_and_bad_input():
    assert label_voxels(np.zeros((0, 3)), np.zeros((2, 3)), np.array([1, 2])).shape == (0,)
    with pytest.raises(ValueError, match="vertex_labels"):
        label_voxels(np.zeros((1, 3)), np.zeros((2, 3)), np.array([1]))
    with pytest.raises(ValueError, match="vertices"):
        label_voxels(np.zeros((1, 3)), np.zeros((0, 3)), np.zeros(0))


def test_body_voxels_at_vertices_take_their_part(body_model):
    """On the real body: points just off each vertex (well inside its neighbourhood) keep its label."""
    from models.body.skeleton import skin

    v = body_model.vertices()
    h, _ = body_model.bones()
    rot = np.broadcast_to(np.eye(3), (31, 3, 3)).copy()
    rot[0] = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])  # turn the body: labels move with it
    posed = skin(v, h, body_model.weights_idx, body_model.weights_val, rot, h[0] + [0.3, 0, 0])
    sel = np.arange(0, len(v), 7)
    lab = label_voxels(posed[sel] + 1e-5, posed, body_model.labels)
    assert np.mean(lab == body_model.labels[sel]) > 0.99
