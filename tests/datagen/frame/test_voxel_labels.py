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


def _lattice(lo, n, step):
    """Cell centres of an (n, n, n) lattice in lexicographic order, as a carved hull lists them."""
    ijk = np.stack(np.meshgrid(*(np.arange(n),) * 3, indexing="ij"), -1).reshape(-1, 3)
    return np.asarray(lo) + (ijk + 0.5) * step


@pytest.mark.parametrize("case", ["surface", "grid", "few", "one_repeated", "collinear"])
def test_compiled_search_finds_a_nearest_vertex(case):
    """The compiled tree (queries in lattice order, each started from the previous answer) finds a vertex
    at scipy's nearest distance for every voxel: vertices on split planes, ties between equidistant
    vertices (the grid, the line and the repeated point have them), fewer than a leaf, all equal."""
    from scipy.spatial import cKDTree

    from datagen.frame import _label_kernels as kern

    rng = np.random.default_rng(7)
    v = {"surface": lambda: rng.normal(size=(3000, 3)),
         "grid": lambda: rng.integers(-3, 4, size=(400, 3)) * 0.1,
         "few": lambda: rng.normal(size=(5, 3)) * 0.2,
         "one_repeated": lambda: np.tile([[0.05, -0.02, 0.1]], (100, 1)),
         "collinear": lambda: np.outer(np.linspace(-0.4, 0.4, 200), [0.3, -0.5, 0.8])}[case]()
    if case == "surface":  # a sphere's surface with voxels inside and around it, like a body in its hull
        v = 0.3 * v / np.linalg.norm(v, axis=1, keepdims=True)
    c = _lattice([-0.45, -0.45, -0.45], 30, 0.03)
    _, ref = cKDTree(v).query(c)
    idx, d2 = kern.nearest(c, *kern.build(v, kern.LEAF_SIZE))
    sq = lambda i: ((c - v[i]) ** 2).sum(1)  # noqa: E731
    assert np.array_equal(sq(idx), sq(ref))  # as near as scipy's answer, to the last bit
    np.testing.assert_array_equal(d2, sq(idx))
    if case == "surface":  # no ties: the very same vertices, so the labels too
        assert np.array_equal(idx, ref)
        labels = np.arange(len(v)) % 31
        assert np.array_equal(label_voxels(c, v, labels), labels[ref].astype(np.int8))


def test_compiled_search_equals_reference_on_a_carved_body(body_model):
    """A posed body's lattice around it: the labels of the compiled search and of scipy's default tree."""
    from models.body.skeleton import skin

    v = body_model.vertices()
    h, _ = body_model.bones()
    rot = np.broadcast_to(np.eye(3), (31, 3, 3)).copy()
    posed = skin(v, h, body_model.weights_idx, body_model.weights_val, rot, h[0])
    lo, hi = posed.min(0) - 0.05, posed.max(0) + 0.05
    step = 0.03
    ijk = np.stack(np.meshgrid(*(np.arange(int(np.ceil(e / step))) for e in hi - lo), indexing="ij"),
                   -1).reshape(-1, 3)
    c = lo + (ijk + 0.5) * step
    a = label_voxels(c, posed, body_model.labels)
    b = label_voxels(c, posed, body_model.labels, reference=True)
    assert len(c) > 5000 and len(set(a.tolist())) > 10
    assert np.array_equal(a, b)
