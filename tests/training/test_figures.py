"""Pose pictures (``training.figures``): the grid layout's sizes, the skeleton drawn where each camera
projects the joints (pixel colours read back from the PNG), the 3D panels, atomic writes.

The scene is synthetic and small: a standing 17-joint skeleton (facing -Y, its left at +X), masks rendered
from tubes around its bones by a ring of cameras, and the hull carved from them."""

from __future__ import annotations

import math

import numpy as np
import pytest
from PIL import Image

from models.body.parts import N_PARTS
from models.body.skeleton import H36M_NAMES
from models.hull.camera import look_at
from models.hull.carve import carve
from models.pose.estimator import PoseResult
from training import figures
from training.figures import (
    CELL_PX,
    LIMBS,
    MAX_COLUMNS,
    SIDE_COLOURS,
    pose_figure,
    pose_layout,
    skeleton_over_masks_figure,
)

pytest.importorskip("matplotlib")

#: Each joint's side, from its name (not from the module under test).
JOINT_SIDE = tuple("L" if n.startswith("left") else "R" if n.startswith("right") else "C" for n in H36M_NAMES)
#: Standing, arms spread (metres, Z up, facing -Y, the person's left at +X), H3.6M order.
JOINTS = np.array([
    [0.0, 0.0, 0.95], [-0.10, 0.0, 0.92], [-0.11, 0.0, 0.50], [-0.12, 0.02, 0.08],
    [0.10, 0.0, 0.92], [0.11, 0.0, 0.50], [0.12, 0.02, 0.08],
    [0.0, 0.0, 1.15], [0.0, 0.0, 1.42], [0.0, -0.02, 1.52], [0.0, -0.03, 1.68],
    [0.18, 0.0, 1.42], [0.34, 0.0, 1.20], [0.46, -0.05, 1.00],
    [-0.18, 0.0, 1.42], [-0.34, 0.0, 1.20], [-0.46, -0.05, 1.00],
])


def _ring(n: int, size=(320, 240)):
    return [look_at([3.0 * np.cos(a), 3.0 * np.sin(a), 1.3], [0.0, 0.0, 0.9], size=size, name=f"cam{k}")
            for k, a in enumerate(np.linspace(0, 2 * np.pi, n, endpoint=False) - np.pi / 2)]


def _masks(cams, joints=JOINTS, radius=0.06):
    """Each camera's mask of tubes of ``radius`` around the bones (points splatted, then closed)."""
    from scipy import ndimage

    rng = np.random.default_rng(0)
    pts = []
    for a, b in LIMBS:
        t = rng.random((600, 1))
        off = rng.normal(size=(600, 3))
        off *= radius * rng.random((600, 1)) ** (1 / 3) / np.linalg.norm(off, axis=1, keepdims=True)
        pts.append(joints[a] + t * (joints[b] - joints[a]) + off)
    pts = np.concatenate(pts)
    out = []
    for c in cams:
        uv = np.rint(c.project(pts)).astype(int)
        m = np.zeros((c.height, c.width), bool)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < c.width) & (uv[:, 1] >= 0) & (uv[:, 1] < c.height)
        m[uv[ok, 1], uv[ok, 0]] = True
        out.append(ndimage.binary_closing(ndimage.binary_dilation(m, iterations=1), iterations=2))
    return out


@pytest.fixture(scope="module")
def scene():
    cams = _ring(8)
    masks = _masks(cams)
    hull = carve(masks, cams, leaf_size=0.03)
    rng = np.random.default_rng(1)
    sample = np.arange(0, len(hull), 3)
    prob = rng.dirichlet(np.ones(N_PARTS), size=len(sample))
    res = PoseResult(hull=hull, sample_index=sample, probabilities=prob, orientation=np.zeros(3),
                     root=JOINTS[0].copy(), part_centres=np.zeros((N_PARTS, 3)), part_confidence=np.ones(N_PARTS),
                     joints_before=JOINTS + rng.normal(scale=0.03, size=JOINTS.shape), joints=JOINTS.copy())
    return cams, masks, res


def _rgb(path) -> np.ndarray:
    return np.asarray(Image.open(path).convert("RGB")).astype(int)


def _side_of(pixel) -> str | None:
    """The skeleton side whose colour ``pixel`` is (within 60 of it in RGB), else None."""
    cols = {s: np.array([int(c[i:i + 2], 16) for i in (1, 3, 5)]) for s, c in SIDE_COLOURS.items()}
    d = {s: np.linalg.norm(pixel - c) for s, c in cols.items()}
    s = min(d, key=d.get)
    return s if d[s] < 60 else None


def _spread(pixel) -> int:
    return int(pixel.max() - pixel.min())


def _segment_distance(p, a, b) -> float:
    ab = b - a
    t = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-12), 0, 1)
    return float(np.linalg.norm(p - (a + t * ab)))


# ------------------------------------------------------------------------------------------- layout
@pytest.mark.parametrize(("n", "rows", "cols"), [(1, 1, 1), (3, 1, 3), (4, 1, 4), (5, 2, 4), (8, 2, 4),
                                                 (13, 4, 4), (20, 5, 4)])
def test_views_fill_rows_of_at_most_four_each_at_least_240_px(n, rows, cols):
    cams = _ring(n, size=(640, 480))
    masks = [np.zeros((480, 640), bool) for _ in cams]
    for m in masks:
        m[100:400, 280:360] = True                                     # a tall, thin "person"
    lay = pose_layout(masks, cams, [JOINTS])
    assert (lay.rows, lay.columns) == (rows, cols) and len(lay.views) == n
    for cell in lay.views:
        x, y, w, h = cell.rect
        assert min(w, h) >= 240 and (w, h) == CELL_PX
        u0, v0, u1, v1 = cell.window
        assert (u1 - u0) / (v1 - v0) == pytest.approx(w / h, rel=1e-9)       # square pixels: aspect kept
        assert u0 <= 280 and u1 >= 359 and v0 <= 100 and v1 >= 399             # the whole person in view
        assert 0 <= x and x + w <= lay.size[0] and 0 <= y and y + h <= lay.size[1]
    rects = [c.rect for c in lay.views] + list(lay.panels)
    for i, (ax, ay, aw, ah) in enumerate(rects):                              # nothing overlaps
        for bx, by, bw, bh in rects[i + 1:]:
            assert ax + aw <= bx or bx + bw <= ax or ay + ah <= by or by + bh <= ay
    assert len(lay.panels) == 2 and all(min(p[2], p[3]) >= 400 for p in lay.panels)


def test_picture_grows_by_one_row_of_views_per_four_cameras():
    masks = [np.ones((240, 320), bool)] * 20
    h = {n: pose_layout(masks[:n]).size[1] for n in (12, 16, 20)}
    step = CELL_PX[1] + figures.GAP_PX
    assert h[16] - h[12] == step and h[20] - h[16] == step
    big = pose_layout(masks[:8], dpi=150)
    assert big.views[0].rect[2:] == (390, 510)                               # sizes scale with dpi


def test_twenty_view_png_is_five_rows_of_four_and_its_size_is_the_layouts(tmp_path, scene):
    cams, masks, res = scene
    cams20 = _ring(20)
    masks20 = _masks(cams20)
    out = pose_figure(tmp_path / "p.png", res, masks20, cameras=cams20, title="20 views")
    lay = pose_layout(masks20, cams20, [res.joints, None])
    assert (lay.rows, lay.columns) == (5, MAX_COLUMNS)
    with Image.open(out) as im:
        assert im.size == lay.size
        assert im.size[1] >= 5 * CELL_PX[1] and im.size[0] >= 4 * CELL_PX[0] + 400


def test_without_masks_the_picture_is_the_two_3d_panels(tmp_path, scene):
    _, _, res = scene
    lay = pose_layout(None)
    assert lay.views == () and len(lay.panels) == 2 and lay.size[0] < 2 * 660
    with Image.open(pose_figure(tmp_path / "only3d.png", res)) as im:
        assert im.size == lay.size


# ------------------------------------------------------------------------------------------- pixels
def test_skeleton_is_drawn_where_each_camera_projects_the_joints(tmp_path, scene):
    cams, masks, res = scene
    out = pose_figure(tmp_path / "pose.png", res, masks, cameras=cams)
    img = _rgb(out)
    lay = pose_layout(masks, cams, [res.joints, None])
    checked = matched = 0
    for cell, cam in zip(lay.views, cams, strict=True):
        xy = cell.to_png(cam.project(res.joints))
        for j, p in enumerate(xy):
            px = img[int(p[1]), int(p[0])]
            assert np.abs(figures._CELL_LUT - px).max(axis=1).min() > 20, (cam.name, j, px)   # drawn over
            near = np.linalg.norm(xy - p, axis=1) < 8
            if np.count_nonzero(near) > 1:
                continue                                                      # another joint's dot on top
            checked += 1
            matched += _side_of(px) == JOINT_SIDE[j] and _spread(px) > 150
        # far from every bone (the cell's bottom corners): the grey of the mask's background
        x, y, w, h = cell.rect
        for corner in (np.array([x + 6.5, y + h - 6.5]), np.array([x + w - 6.5, y + h - 6.5])):
            assert min(_segment_distance(corner, xy[a], xy[b]) for a, b in LIMBS) > 25
            assert _spread(img[int(corner[1]), int(corner[0])]) < 45
    assert checked >= 0.4 * len(cams) * len(JOINT_SIDE) and matched == checked, (checked, matched)


def test_a_bone_leaving_the_view_is_cut_at_its_frame(tmp_path, scene):
    cams, masks, res = scene
    far = res.joints.copy()
    far[13] = [8.0, -0.05, 1.0]                  # the left wrist 8 m to the side: beyond the crop's reach
    wild = PoseResult(**{**res.__dict__, "joints": far})
    img = _rgb(pose_figure(tmp_path / "far.png", wild, masks, cameras=cams, hull_projection=False))
    lay = pose_layout(masks, cams, [far])
    cell, cam = lay.views[0], cams[0]            # the front camera: the wrist off to the image's right
    x, y, w, h = cell.rect
    a, b = cell.to_png(cam.project(far[[12, 13]]))
    assert b[0] > x + w + 20                                                 # projected past the frame
    row = a[1] + (b[1] - a[1]) * (x + w - 6 - a[0]) / (b[0] - a[0])          # the forearm at the frame's edge
    assert _side_of(img[int(row), x + w - 6]) == "L"
    gap = img[int(row) - 3:int(row) + 4, x + w + 1:x + w + figures.GAP_PX - 1]
    assert (gap == 255).all()                                                # nothing between the views


def test_without_cameras_the_views_show_the_masks_only(tmp_path, scene):
    cams, masks, res = scene
    img = _rgb(pose_figure(tmp_path / "masks.png", res, masks))
    lay = pose_layout(masks, None, [res.joints])
    inside = 0
    for cell, cam, m in zip(lay.views, cams, masks, strict=True):
        for p, uv in zip(cell.to_png(cam.project(res.joints)), cam.project(res.joints), strict=True):
            if m[int(round(uv[1])), int(round(uv[0]))]:
                inside += 1
                assert _spread(img[int(p[1]), int(p[0])]) < 45                 # the mask's grey, no skeleton
    assert inside >= 0.8 * len(cams) * len(JOINTS)


def test_3d_panels_show_both_sides_of_the_skeleton_from_the_persons_front(tmp_path, scene):
    cams, masks, res = scene
    img = _rgb(pose_figure(tmp_path / "p3d.png", res, masks, cameras=cams))
    lay = pose_layout(masks, cams, [res.joints])
    for x, y, w, h in lay.panels:
        panel = img[y:y + h, x:x + w].reshape(-1, 3)
        sides = [_side_of(p) for p in panel[_spread_all(panel) > 150]]
        assert sides.count("L") > 150 and sides.count("R") > 150 and sides.count("C") > 50
    for yaw in (0.0, 30.0, 120.0, -150.0):
        c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
        J = JOINTS @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
        az = figures._facing_azimuth(J)
        assert ((az - (yaw - 90.0) + 180) % 360) - 180 == pytest.approx(0.0, abs=1e-6)


def _spread_all(pixels) -> np.ndarray:
    return pixels.max(axis=1) - pixels.min(axis=1)


def test_truth_is_drawn_green_in_the_views(tmp_path, scene):
    cams, masks, res = scene
    truth = JOINTS + np.array([0.25, 0.0, 0.0])                              # beside the fit
    img = _rgb(pose_figure(tmp_path / "t.png", res, masks, truth=truth, cameras=cams))
    lay = pose_layout(masks, cams, [res.joints, truth])
    cell, cam = lay.views[0], cams[0]                                        # the front camera (at -Y)
    a, b = 2, 3                                                              # the right shin, away from the fit
    mid = cell.to_png(cam.project(truth[[a, b]]).mean(axis=0, keepdims=True))[0]
    patch = img[int(mid[1]) - 1:int(mid[1]) + 2, int(mid[0]) - 1:int(mid[0]) + 2].reshape(-1, 3)
    green = patch[:, 1] - patch[:, [0, 2]].max(axis=1)
    assert green.max() > 70 and patch[:, 1].max() > 120, patch               # on the line: green
    far = cell.to_png(cam.project(truth[[a, b]] + np.array([0.25, 0.0, 0.0])).mean(axis=0, keepdims=True))[0]
    assert _spread(img[int(far[1]), int(far[0])]) < 45                       # 25 cm beside it: grey


def test_real_capture_grid_helper_draws_each_skeleton_in_its_colour(tmp_path, scene):
    cams, masks, res = scene
    other = JOINTS + np.array([0.0, 0.0, 0.3])
    out = skeleton_over_masks_figure(tmp_path / "s.png", masks[:5], cams[:5], {"all": JOINTS, "sub": other},
                                     {"all": "#ff0000", "sub": "#00ffff"})
    img = _rgb(out)
    lay = pose_layout(masks[:5], cams[:5], [JOINTS, other], with_3d=False)
    assert (lay.rows, lay.columns, lay.panels) == (2, 4, ()) and img.shape[:2] == lay.size[::-1]
    cell, cam = lay.views[0], cams[0]
    for J, want in ((JOINTS, (255, 0, 0)), (other, (0, 255, 255))):
        p = cell.to_png(cam.project(J[[10]]))[0]                             # the head: clear of the other set
        assert np.abs(img[int(p[1]), int(p[0])] - want).max() < 60


# ------------------------------------------------------------------------------------------- atomic writes
def test_a_failed_picture_leaves_the_previous_file_and_no_temp_files(tmp_path, scene, monkeypatch):
    cams, masks, res = scene
    path = tmp_path / "pose.png"
    path.write_bytes(b"previous")

    def fail(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(Image.Image, "save", fail)                          # encoding fails
    with pytest.raises(OSError, match="disk full"):
        pose_figure(path, res, masks, cameras=cams)
    monkeypatch.undo()
    monkeypatch.setattr("models.store.files.os.replace", fail)              # the final rename fails
    with pytest.raises(OSError, match="disk full"):
        pose_figure(path, res, masks, cameras=cams)
    assert path.read_bytes() == b"previous" and sorted(p.name for p in tmp_path.iterdir()) == ["pose.png"]
    monkeypatch.undo()
    pose_figure(path, res, masks, cameras=cams)
    with Image.open(path) as im:
        assert im.format == "PNG" and im.size == pose_layout(masks, cams, [res.joints]).size
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pose.png"]


def test_mismatched_masks_and_cameras_are_refused(tmp_path, scene):
    cams, masks, res = scene
    with pytest.raises(ValueError, match="8 masks but 7 cameras"):
        pose_figure(tmp_path / "x.png", res, masks, cameras=cams[:7])
    assert not (tmp_path / "x.png").exists()
