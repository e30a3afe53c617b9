"""Re-render check: the exported BVH of a known motion, skinned on the true shape, re-renders to the input
silhouettes (IoU ~1); a wrong motion does not."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image


@pytest.fixture(scope="module")
def capture(body_model, tmp_path_factory):
    pytest.importorskip("pyrender")
    from datagen.mocap.motions import builtin_motions
    from datagen.render import make_renderer
    from models.body.skeleton import skin
    from models.hull.silhouettes import discover
    from models.offline.camera_rigs import default_rig

    cams = default_rig(160, 120, f=140.0)
    m = {m.name: m for m in builtin_motions()}["box"]
    coeffs = body_model.sample_coefficients(np.random.default_rng(5))
    h, t = body_model.bones(coeffs)
    V = body_model.vertices(coeffs)
    R, root = m.rotations[::12], m.root_position[::12] * [0, 0, 1]
    folder = tmp_path_factory.mktemp("cap")
    rend = make_renderer("pyrender")
    for f in range(len(R)):
        verts = skin(V, h, body_model.weights_idx, body_model.weights_val, R[f], root[f])
        for cam, mask in zip(cams, rend.render(verts, body_model.faces, cams), strict=True):
            Image.fromarray(np.asarray(mask, dtype=np.uint8) * 255).save(folder / f"{cam.name}_{f:04d}.png")
    return discover(folder, cams), coeffs, h, t, R, root


def test_true_motion_re_renders_to_the_input(capture, body_model, tmp_path):
    from datagen.preview.rerender import rerender_report
    from models.pose.bvh_export import write_bvh

    seq, coeffs, h, t, R, root = capture
    write_bvh(tmp_path / "motion.bvh", h, t, R, root, 30.0)
    rep = rerender_report(tmp_path, seq, body_model, coeffs=coeffs, progress=False)
    iou = np.array(rep["iou"])
    assert iou.shape == (len(R), 4) and iou.min() > 0.97, iou
    assert rep["rest_skeleton_deviation_m"] < 1e-5
    assert json.loads((tmp_path / "rerender.json").read_text())["iou_mean"] == rep["iou_mean"]
    sheet = Image.open(tmp_path / "rerender.png")
    assert sheet.width > 4 * 100 and sheet.height > len(rep["sheet"]["frames"]) * 100


def test_a_wrong_motion_scores_lower(capture, body_model, tmp_path):
    from datagen.preview.rerender import rerender_report
    from models.pose.bvh_export import write_bvh

    seq, coeffs, h, t, R, root = capture
    write_bvh(tmp_path / "motion.bvh", h, t, R[::-1], root + [0.08, 0.0, 0.0], 30.0)
    rep = rerender_report(tmp_path, seq, body_model, coeffs=coeffs, progress=False)
    assert rep["iou_mean"] < 0.8
    write_bvh(tmp_path / "short.bvh", h, t, R[:2], root[:2], 30.0)
    with pytest.raises(ValueError, match="frames"):
        rerender_report(tmp_path, seq, body_model, coeffs=coeffs, bvh_name="short.bvh", progress=False)
