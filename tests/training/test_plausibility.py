"""training.plausibility's measures without ground truth: strict containment in the hull and in every mask
(with the distance outside), the subsets' yaw spread, and the fields ``annotate_sequence`` adds to a
posed sequence folder."""

from __future__ import annotations

import json

import numpy as np
import pytest

from models.body.skeleton import H36M_NAMES
from models.hull.camera import look_at
from models.hull.voxels import VoxelGrid
from training.plausibility import (
    annotate_sequence,
    hull_outside_mm,
    joints_inside_hull,
    joints_inside_masks,
    mask_containment,
    mask_outside_mm,
    yaw_spread,
)

RW = H36M_NAMES.index("right_wrist")


def _cube_hull(n=10, size=0.02):
    g = np.arange(n)
    ijk = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    return VoxelGrid(np.zeros(3), size, ijk)


def test_a_joint_one_voxel_outside_the_hull_is_outside_with_its_distance():
    hull = _cube_hull()                                     # cells 0..9: the cube [0, 0.2)^3
    joints = np.array([[0.10, 0.10, 0.10],                  # inside
                       [0.21, 0.11, 0.11],                  # centre of cell (10, 5, 5): one voxel out
                       [0.30, 0.10, 0.10],                  # 10 cm beyond the face
                       [0.23, 0.23, 0.11]])                 # off an edge: 3 cm in x and in y
    cells = {tuple(c) for c in hull.ijk.tolist()}
    assert (9, 5, 5) in cells and (10, 5, 5) not in cells   # a face neighbour is occupied: slack would say inside
    assert joints_inside_hull(joints, hull).tolist() == [True, False, False, False]
    assert hull_outside_mm(joints, hull) == pytest.approx([0.0, 10.0, 100.0, 1000 * np.hypot(0.03, 0.03)])
    assert hull_outside_mm(joints, VoxelGrid(np.zeros(3), 0.02, np.zeros((0, 3), int))).tolist() == [np.inf] * 4


def _ring(n=4, size=(160, 120)):
    return [look_at([2.5 * np.cos(a), 2.5 * np.sin(a), 1.0], [0, 0, 1.0], size=size, name=f"c{k}")
            for k, a in enumerate(np.linspace(0, 2 * np.pi, n, endpoint=False))]


def _skeleton():
    """17 joints 5 cm apart on the ring's axis, but the right wrist 0.42 m off it (15 px off the others'
    column in every view): every one inside a mask that is all silhouette."""
    J = np.zeros((17, 3))
    J[:, 2] = 0.6 + 0.05 * np.arange(17)
    J[RW] = [0.3, 0.3, 1.0]
    return J


def test_inside_every_mask_and_a_hand_outside_one_mask_by_its_distance():
    cams = _ring()
    J = _skeleton()
    full = [np.ones((c.height, c.width), bool) for c in cams]
    c = mask_containment(J, full, cams)
    assert c["joints_inside_every_mask"] == 1.0 and c["outside"] == {} and "no slack" in c["rule"]

    masks = [m.copy() for m in full]                        # a hole of radius 8 px around the wrist in c2 only
    uv, z = cams[2].project(J[RW:RW + 1], return_depth=True)
    u, v = np.rint(uv[0]).astype(int)
    yy, xx = np.mgrid[:120, :160]
    masks[2][np.hypot(xx - u, yy - v) <= 8] = False
    inside = joints_inside_masks(J, masks, cams)
    assert inside.sum() == 17 * 4 - 1 and not inside[RW, 2]
    c = mask_containment(J, masks, cams)
    assert c["joints_inside_every_mask"] == pytest.approx(16 / 17, abs=1e-4)
    assert list(c["outside"]) == ["right_wrist"] and c["outside"]["right_wrist"]["views"] == ["c2"]
    f = 0.5 * (cams[2].K[0, 0] + cams[2].K[1, 1])
    assert c["outside"]["right_wrist"]["distance_mm"] == pytest.approx(1000 * np.sqrt(65) * z[0] / f, abs=0.06)


def test_a_joint_behind_a_camera_or_off_its_image_is_outside():
    cams = _ring()
    full = [np.ones((c.height, c.width), bool) for c in cams]
    J = np.array([[0.0, 0.0, 1.0], [3.0, 0.0, 1.0], [0.0, 0.0, 4.0]])   # centre; behind c0; above every image
    d = mask_outside_mm(J, full, cams)
    assert (d[0] == 0).all()
    assert d[1, 0] == np.inf and d[1, 1] > 0 and d[1, 2] == 0 and d[1, 3] > 0     # off c1's and c3's images
    assert np.isfinite(d[2]).all() and (d[2] > 0).all()
    c = mask_containment(J, full, cams)
    names = list(c["outside"])
    assert names == [H36M_NAMES[1], H36M_NAMES[2]] and c["outside"][H36M_NAMES[1]]["distance_mm"] is None


def test_yaw_spread_is_measured_on_the_circle():
    assert yaw_spread([350, 10, 0])["range_deg"] == pytest.approx(20)
    assert yaw_spread([-19.0, -15.6, -34.9, -60.9, -30.2])["range_deg"] == pytest.approx(45.3)
    s = yaw_spread([-10, 10])
    assert s["circular_std_deg"] == pytest.approx(np.degrees(np.sqrt(-2 * np.log(np.cos(np.radians(10))))))
    assert yaw_spread([170, -170])["range_deg"] == pytest.approx(20)
    assert yaw_spread([5]) == {"range_deg": 0.0, "circular_std_deg": 0.0}


def test_annotate_sequence_adds_containment_and_rerender_iou_to_frames_and_summary(tmp_path):
    from PIL import Image

    from models.hull.silhouettes import discover

    cams = _ring()
    J = _skeleton()
    for n in (0, 1):
        for k, c in enumerate(cams):
            uv = np.rint(c.project(J)).astype(int)
            m = np.zeros((c.height, c.width), np.uint8)     # a box round the joints' projections, 12 px margin
            m[uv[:, 1].min() - 12:uv[:, 1].max() + 13, uv[:, 0].min() - 12:uv[:, 0].max() + 13] = 255
            if n == 1 and k == 2:                           # frame 1: the wrist falls outside c2's mask
                uv = np.rint(c.project(J[RW:RW + 1])[0]).astype(int)
                m[uv[1] - 5:uv[1] + 6, uv[0] - 5:uv[0] + 6] = 0
            Image.fromarray(m).save(tmp_path / f"{c.name}_{n}.png")
    seq = discover(tmp_path, cams)
    out = tmp_path / "out"
    (out / "frames").mkdir(parents=True)
    np.savez(out / "pose.npz", joints=np.stack([J, J]), frames=np.array([0, 1]))
    for n in (0, 1):
        (out / "frames" / f"frame_{n:06d}.json").write_text(json.dumps({"frame": n, "joints_after_fit": J.tolist()}))
    (out / "sequence.json").write_text(json.dumps({"frames": 2}))
    rep = {"frames": [0, 1], "cameras": [c.name for c in cams], "iou": [[0.9, 0.8, 0.7, 0.6], [0.5, 0.5, 0.5, 0.5]]}
    added = annotate_sequence(out, seq, rep)
    s = json.loads((out / "sequence.json").read_text())
    assert s["frames"] == 2                                 # the existing fields stay
    assert s["containment"]["joints_inside_every_mask"] == pytest.approx((17 + 16) / 34, abs=1e-4)
    assert s["containment"]["frames_with_every_joint_inside"] == 0.5
    assert s["containment"]["frames_outside_per_joint"] == {"right_wrist": 1}
    assert s["rerender_iou_per_view"] == {"c0": 0.7, "c1": 0.65, "c2": 0.6, "c3": 0.55}
    assert s["rerender_iou_mean"] == pytest.approx(0.625) and added["rerender_iou_mean"] == s["rerender_iou_mean"]
    f0, f1 = (json.loads((out / "frames" / f"frame_{n:06d}.json").read_text()) for n in (0, 1))
    assert f0["joints_after_fit"] == J.tolist()
    assert f0["containment"]["outside"] == {} and f0["rerender_iou_mean"] == pytest.approx(0.75)
    assert f1["containment"]["outside"]["right_wrist"]["views"] == ["c2"] and f1["rerender_iou"]["c2"] == 0.5
    annotate_sequence(out, seq)                             # without a re-render: its per-frame fields go
    f0 = json.loads((out / "frames" / "frame_000000.json").read_text())
    assert "rerender_iou" not in f0 and "containment" in f0
