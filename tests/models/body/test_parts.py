import numpy as np
import pytest

from datagen.body import makehuman as mh
from models.body.parts import JOINT_PARTS, MIRROR, N_PARTS, PART_TABLE, PARTS, label_vertices, part_targets
from models.body.skeleton import BONE_INDEX


@pytest.fixture(scope="module")
def bodies(body_model):
    rng = np.random.default_rng(3)
    cs = [None] + list(body_model.sample_coefficients(rng, 4))
    return [(body_model.vertices(c), *body_model.bones(c)) for c in cs]


def test_every_part_nonempty_every_vertex_labelled(body_model, bodies, mpfb2):
    mirror = mh.load_mirror(mpfb2)
    for v, h, t in bodies:
        lab = label_vertices(v, h, t, body_model.weights_idx, body_model.weights_val, mirror=mirror)
        assert lab.shape == (len(v),) and lab.min() >= 0 and lab.max() < N_PARTS
        assert np.all(np.bincount(lab, minlength=N_PARTS) > 0)


def test_left_right_mirror(body_model, bodies, mpfb2):
    mirror = mh.load_mirror(mpfb2)
    for v, h, t in bodies:
        # Without the map the right side is labelled by the reflected rule; it must agree with the map.
        lab = label_vertices(v, h, t, body_model.weights_idx, body_model.weights_val)
        off_mid = np.abs(v[:, 0]) > 0.01
        agree = (lab[mirror] == MIRROR[lab])[off_mid].mean()
        assert agree > 0.985, agree  # MakeHuman's skin weights are not exactly symmetric
        lab_map = label_vertices(v, h, t, body_model.weights_idx, body_model.weights_val, mirror=mirror)
        assert np.array_equal(lab_map[mirror][off_mid], MIRROR[lab_map][off_mid])
        # Left parts sit on the body's left (+X), right parts on its right.
        for i, p in enumerate(PARTS):
            if p[0] in "LR" and p != "Neck":
                side = np.median(v[lab == i, 0])
                assert (side > 0) == (p[0] == "L"), p


def test_joint_parts_sit_around_their_joint(body_model, bodies):
    for v, h, t in bodies:
        lab = label_vertices(v, h, t, body_model.weights_idx, body_model.weights_val)
        targets = part_targets(h, t)
        for i in JOINT_PARTS:
            pts = v[lab == i]
            d = np.linalg.norm(pts - targets[i], axis=1)
            assert d.max() < 0.13, (PARTS[i], d.max())
            # the joint is closer to its part's centroid than to any other part's
            cents = np.array([v[lab == k].mean(axis=0) for k in range(N_PARTS)])
            dist = np.linalg.norm(cents - targets[i], axis=1)
            assert np.argmin(dist) == i, (PARTS[i], PARTS[int(np.argmin(dist))])


def test_part_table_points_at_real_joints():
    for p in PARTS:
        kind, refs = PART_TABLE[p]
        assert kind in ("joint", "segment")
        assert len(refs) == (1 if kind == "joint" else 2)
        assert all(r[0] in BONE_INDEX and r[1] in ("head", "tail") for r in refs)
    assert len(JOINT_PARTS) == 11


def test_stored_labels_match_rule(body_model, mpfb2):
    v, (h, t) = body_model.vertices(), body_model.bones()
    lab = label_vertices(v, h, t, body_model.weights_idx, body_model.weights_val, mirror=mh.load_mirror(mpfb2))
    assert np.array_equal(lab, body_model.labels)
