"""Real captures in: ``models.offline.realcapture`` (CalibParams + masks -> our rig), ``hullforge rig import-calib``,
``hullforge pose`` on real masks with 4 and 20 cameras, ``hullforge plausibility``.

The first test needs no shared data: a known rig is written in the file's convention (world = camera 0,
decimetres) with masks of a box-shaped "person", and the import must recover metres, Z up and the floor.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hullforge.cli import main
from models.hull.camera import look_at, save_rig
from models.offline.realcapture import CalibrationFormatError, find_masks, import_calibration, read_calib_params
from tests.conftest import copy_artifacts
from tests.shared_paths import SHARED, requires_shared

LKB = SHARED / "realcapture" / "tsinghua_lkB"


def _write_calib(path: Path, cams, unit_per_m: float = 10.0) -> None:
    """Cameras (metres, Z up) -> a CalibParams file whose world is camera 0's frame in 1/unit_per_m metres."""
    R0, t0 = cams[0].R, cams[0].t
    blocks = []
    for i, c in enumerate(cams):
        R = c.R @ R0.T                           # X_file = unit * (R0 X + t0)
        t = unit_per_m * (c.t - R @ t0)
        K = c.K.copy()
        K[0, 1] = -0.7                           # the real files carry a small skew
        rows = [str(i)] + ["\t".join(f"{v:.6f}" for v in r) for r in K] + ["0.000000\t0.000000"]
        rows += ["\t".join(f"{v:.6f}" for v in np.r_[R[k], t[k]]) for k in range(3)]
        blocks.append("\n".join(rows))
    path.write_text("\n\n".join(blocks) + "\n")


def _box_masks(cams, lo, hi, step=0.01):
    from scipy import ndimage

    g = [np.arange(a, b + 1e-9, step) for a, b in zip(lo, hi, strict=True)]
    pts = np.stack(np.meshgrid(*g, indexing="ij"), -1).reshape(-1, 3)
    masks = []
    for c in cams:
        uv = np.rint(c.project(pts)).astype(int)
        m = np.zeros((c.height, c.width), bool)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < c.width) & (uv[:, 1] >= 0) & (uv[:, 1] < c.height)
        m[uv[ok, 1], uv[ok, 0]] = True
        masks.append(ndimage.binary_closing(m, iterations=2))
    return masks


def test_import_recovers_metres_up_and_floor_of_a_known_rig(tmp_path):
    from PIL import Image

    ring = [look_at([2.5 * np.cos(a), 2.5 * np.sin(a), 1.5 + 0.2 * (k % 2)], [0.3, -0.2, 1.0], size=(320, 240),
                    name=f"c{k}") for k, a in enumerate(np.linspace(0, 2 * np.pi, 8, endpoint=False) + 0.3)]
    lo, hi = np.array([0.1, -0.35, 0.0]), np.array([0.5, -0.05, 1.75])      # a 1.75 m "person" on the floor
    masks = _box_masks(ring, lo, hi)
    (tmp_path / "m").mkdir()
    for k, m in enumerate(masks):
        Image.fromarray((m * 255).astype(np.uint8)).save(tmp_path / "m" / f"shot_{k}_mask.png")
    _write_calib(tmp_path / "calib.txt", ring)
    assert [c.index for c in read_calib_params(tmp_path / "calib.txt")] == list(range(8))
    cams, rep = import_calibration(tmp_path / "calib.txt", tmp_path / "m")
    assert rep["units"]["unit"] == "dm" and rep["units"]["hull_height_m"] == pytest.approx(1.75, abs=0.06)
    # The recovered frame differs from the true one by a rotation about Z and a horizontal shift only.
    true_c = np.array([c.center for c in ring])
    got_c = np.array([c.center for c in cams])
    assert np.abs(got_c[:, 2] - true_c[:, 2]).max() < 0.03                  # heights above the floor
    d_true = np.linalg.norm(true_c[:, None] - true_c[None], axis=-1)
    d_got = np.linalg.norm(got_c[:, None] - got_c[None], axis=-1)
    assert np.abs(d_true - d_got).max() < 1e-3                              # metres
    assert -0.15 < rep["person"]["hull_min_m"][2] < 0                       # the unseen wedge under the "feet"
    assert rep["floor"]["hull_below_floor_m"] == pytest.approx(-rep["person"]["hull_min_m"][2], abs=0.01)
    assert rep["person"]["inside_default_bounds"]
    # a world point projects to the same pixel through either rig (same cameras, new frame)
    p_true = np.array([0.3, -0.2, 1.0])
    foot = rep["person"]
    assert np.linalg.norm(np.array(foot["footprint_centre_m"]) - 0) < 1.0
    uv0 = ring[3].project(p_true[None])
    # where is p_true in the new frame: solve from two cameras' rays is overkill; use the rig's mapping instead
    R_rel = cams[0].R.T @ ring[0].R                                         # new <- true rotation
    assert np.allclose(R_rel[:, 2], [0, 0, 1], atol=0.02)                   # Z stays Z
    c_new = R_rel @ (p_true - ring[0].center) + cams[0].center
    assert np.allclose(cams[3].project(c_new[None]), uv0, atol=1.0)


def test_mask_names_map_to_camera_indices(tmp_path):
    for i in range(20):
        (tmp_path / f"lkB_000{i}_segmented.png").write_bytes(b"")
    m = find_masks(tmp_path, range(20))
    assert m[12].name == "lkB_00012_segmented.png" and m[1].name == "lkB_0001_segmented.png"
    with pytest.raises(CalibrationFormatError, match="20"):
        find_masks(tmp_path, range(21))


def test_bad_calibration_names_the_block_and_field(tmp_path):
    p = tmp_path / "c.txt"
    p.write_text("0\n1 0 0\n0 1 0\n0 0 1\n0.1 0.2\n1 0 0 0\n0 1 0 0\n0 0 1 0\n\n1\n1 0 0\n0 1 0\n0 0 1\n0.1\n"
                 "1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    with pytest.raises(CalibrationFormatError, match=r"camera block 2 \(camera 1\): field distortion"):
        read_calib_params(p)


def test_opaque_rgba_mask_is_read_by_its_colour(tmp_path):
    from PIL import Image

    from models.hull.silhouettes import read_mask

    a = np.zeros((6, 8, 4), np.uint8)
    a[..., 3] = 255                              # opaque everywhere (lkB_0002_segmented.png is like this)
    a[2:4, 3:5, :3] = 255
    Image.fromarray(a, "RGBA").save(tmp_path / "m.png")
    assert read_mask(tmp_path / "m.png").sum() == 4
    a[..., 3] = 0
    a[1, 1, 3] = 255                             # a real alpha matte still wins
    Image.fromarray(a, "RGBA").save(tmp_path / "m.png")
    assert read_mask(tmp_path / "m.png").sum() == 1


@requires_shared("realcapture/tsinghua_lkB/CalibParamsB.txt")
def test_real_capture_imports_to_metres_z_up_floor_zero(tmp_path):
    from models.hull.camera import load_rig
    from models.hull.carve import carve
    from models.hull.silhouettes import read_silhouettes
    from training.plausibility import hull_reprojection, iou

    rig = tmp_path / "rig.json"
    assert main(["rig", "import-calib", str(LKB / "CalibParamsB.txt"), "--masks", str(LKB / "masks"),
                 "--out", str(rig)]) == 0
    rep = json.loads(rig.with_suffix(".report.json").read_text())
    # ~15 file units tall: 1.5 m if they are decimetres (the only unit giving an adult height)
    assert rep["units"]["unit"] == "dm" and 1.4 < rep["units"]["hull_height_m"] < 1.6
    assert rep["up"]["hull_axis_vs_up_deg"] < 3 and rep["up"]["ring_vs_image_up_deg"] < 2
    assert 0.08 < rep["floor"]["hull_below_floor_m"] < 0.2             # the unseen wedge under the skirt's hem
    cams = load_rig(rig)
    heights = np.array([c.center[2] for c in cams])
    assert len(cams) == 20 and np.ptp(heights) < 0.1 and 1.0 < heights.mean() < 2.5    # a level ring
    masks, cams, names = read_silhouettes(LKB / "masks", rig)
    assert names[12] == "lkB_00012_segmented.png"
    hull = carve(masks, cams, bounds=(np.array([-1.5, -1.5, -0.3]), np.array([1.5, 1.5, 2.2])), leaf_size=0.02)
    z = hull.centres()[:, 2]
    area = {h: np.sum(np.abs(z - h) < 0.011) for h in (-0.1, 0.03, 0.1)}
    assert area[-0.1] < 0.6 * area[0.03] and area[0.1] > 0.85 * area[0.03], area   # the floor: where the wedge begins
    assert 1.35 < z.max() < 1.6
    hull = carve(masks, cams, leaf_size=0.02)                                 # our default volume
    ious = [iou(hull_reprojection(hull, c), m) for c, m in zip(cams, masks, strict=True)]
    assert min(ious) > 0.8, ious


# ------------------------------------------------------------------ slow: with the tiny models
@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory, tiny_trained):
    base = tmp_path_factory.mktemp("realcap")
    root = copy_artifacts(tiny_trained, base / "artifacts")
    rig = base / "lkB.json"
    assert main(["rig", "import-calib", str(LKB / "CalibParamsB.txt"), "--masks", str(LKB / "masks"),
                 "--out", str(rig)]) == 0
    return root, rig


@pytest.mark.slow
@requires_shared("realcapture/tsinghua_lkB/CalibParamsB.txt")
@pytest.mark.parametrize("n_views", [4, 20])
def test_pose_on_real_masks_with_4_and_20_cameras(tiny_models, tmp_path, n_views):
    from models.hull.camera import load_rig

    root, rig = tiny_models
    cams = load_rig(rig)
    sub = tmp_path / "rig.json"
    save_rig(sub, [cams[i] for i in range(0, 20, 20 // n_views)][:n_views])
    out = tmp_path / "pose.json"
    assert main(["pose", "--silhouettes", str(LKB / "masks"), "--cameras", str(sub), "--out", str(out),
                 "--artifacts", str(root)]) == 0
    res = json.loads(out.read_text())
    J = np.array(res["joints_after_fit"])
    assert J.shape == (17, 3) and len(res["inputs"]["cameras"]) == n_views
    assert res["inputs"]["silhouettes"][0] == "lkB_0000_segmented.png"
    # tiny models: a sanity bound (the skeleton is on the person, 1.5 m tall at the rig's centre), not accuracy
    assert -0.4 < J[:, 2].min() and J[:, 2].max() < 2.0 and np.abs(J[:, :2]).max() < 1.0
    assert np.linalg.norm(J.mean(axis=0)[:2] - [0.09, 0.02]) < 0.35


@pytest.mark.slow
@requires_shared("realcapture/tsinghua_lkB/CalibParamsB.txt")
def test_pose_views_picks_cameras_of_the_rig_and_reports_containment(tiny_models, tmp_path):
    root, rig = tiny_models
    views = ["lkB_0000_segmented", "lkB_0005_segmented", "lkB_00010_segmented", "lkB_00015_segmented"]
    out = tmp_path / "pose.json"
    assert main(["pose", "--silhouettes", str(LKB / "masks"), "--cameras", str(rig), "--views", ",".join(views),
                 "--out", str(out), "--artifacts", str(root)]) == 0
    res = json.loads(out.read_text())
    assert res["inputs"]["cameras"] == views and res["inputs"]["silhouettes"][1] == "lkB_0005_segmented.png"
    c = res["containment"]
    assert c["joints_inside_every_mask"] == pytest.approx(1 - len(c["outside"]) / 17, abs=1e-4)
    assert all(set(o["views"]) <= set(views) and o["distance_mm"] > 0 for o in c["outside"].values())
    folder = tmp_path / "seq"                                   # the same frame as a sequence folder
    assert main(["pose", "--silhouettes", str(LKB / "masks"), "--cameras", str(rig), "--views", ",".join(views),
                 "--out", str(folder), "--artifacts", str(root), "-q"]) == 0
    s = json.loads((folder / "sequence.json").read_text())
    assert s["cameras"] == views and 0 <= s["containment"]["joints_inside_every_mask"] <= 1
    f = json.loads((folder / "frames" / "frame_000000.json").read_text())
    assert f["containment"]["joints_inside_every_mask"] == s["containment"]["joints_inside_every_mask"]


@pytest.mark.slow
@requires_shared("realcapture/tsinghua_lkB/CalibParamsB.txt")
def test_plausibility_report_on_the_real_capture(tiny_models, tmp_path):
    root, rig = tiny_models
    out = tmp_path / "plaus"
    assert main(["plausibility", "--rig", str(rig), "--masks", str(LKB / "masks"), "--out", str(out),
                 "--artifacts", str(root)]) == 0
    r = json.loads((out / "plausibility.json").read_text())
    assert 1.35 < r["hull"]["height_m"] < 1.6 and r["hull"]["reprojection_iou_mean"] > 0.85
    assert len(r["hull"]["reprojection_iou"]) == 20
    s = r["subsets"]
    assert len(s["cameras"]) == 5 and all(len(c) == 4 for c in s["cameras"])
    assert len({n for c in s["cameras"] for n in c}) == 20                     # disjoint
    assert 0 < s["pairwise_mean_joint_distance_mm"] < 1000
    a = r["all_views"]
    for k in ("joints_inside_hull", "joints_inside_every_mask"):
        assert 0 <= a[k] <= 1
    # strict containment: a joint outside is named, with a positive distance, and the fraction counts it
    assert sorted(a["joints_outside_hull_mm"]) == sorted(a["joints_outside_hull"])
    assert a["joints_inside_hull"] == pytest.approx(1 - len(a["joints_outside_hull"]) / 17)
    assert all(v > 0 for v in a["joints_outside_hull_mm"].values())
    assert a["joints_inside_every_mask"] == pytest.approx(1 - len(a["joints_outside_a_mask_mm"]) / 17)
    assert "own cell" in a["hull_rule"] and "no slack" in a["mask_rule"]
    ys = np.mod(s["yaw_deg"], 360)
    assert 0 <= s["yaw_spread"]["range_deg"] <= np.ptp(ys) + 1e-9 and s["yaw_spread"]["circular_std_deg"] >= 0
    assert len(r["all_views"]["skeleton"]["lengths_m"]) == 16
    assert (out / "skeleton_views.png").stat().st_size > 10_000
    assert "reprojection IoU" in (out / "plausibility.md").read_text()


def test_calibration_values_are_checked_naming_the_file_and_a_camera_without_a_block_is_refused(tmp_path):
    """NaN / huge numbers are refused at parse time and a camera's own checks (focal length...) name the
    calibration file; a mask whose camera block is missing is an error, not a rig quietly one camera short."""
    from PIL import Image

    ring = [look_at([2.5 * np.cos(a), 2.5 * np.sin(a), 1.5], [0.3, -0.2, 1.0], size=(160, 120), name=f"c{k}")
            for k, a in enumerate(np.linspace(0, 2 * np.pi, 6, endpoint=False))]
    (tmp_path / "m").mkdir()
    for k, m in enumerate(_box_masks(ring, np.array([0.1, -0.35, 0.0]), np.array([0.5, -0.05, 1.75]), step=0.02)):
        Image.fromarray((m * 255).astype(np.uint8)).save(tmp_path / "m" / f"shot_{k}_mask.png")
    _write_calib(tmp_path / "calib.txt", ring)
    import_calibration(tmp_path / "calib.txt", tmp_path / "m")
    text = (tmp_path / "calib.txt").read_text()
    blocks = text.strip().split("\n\n")
    fy = blocks[1].splitlines()[2].split()[1]
    for name, bad, match in (
            ("nan", text.replace(fy, "nan", 1), r"nan.txt: camera block 1 \(camera 0\): field K must hold finite"),
            ("huge", text.replace(fy, "1e300", 1), r"huge.txt: camera block 1 \(camera 0\): field K must hold finite"),
            ("negative", text.replace(fy, "-" + fy, 1), r"negative.txt: camera 0: Camera 'shot_0_mask': field 'K' "
                                                        "needs focal lengths"),
            ("dropped", "\n\n".join(blocks[:2] + blocks[3:]) + "\n", r"mask shot_2_mask.png \(index 2\) has no "
                                                                     "camera block")):
        (tmp_path / f"{name}.txt").write_text(bad)
        with pytest.raises(CalibrationFormatError, match=match):
            import_calibration(tmp_path / f"{name}.txt", tmp_path / "m")


def test_plausibility_checks_its_numbers_and_loads_the_versions_asked_for(tmp_path, monkeypatch):
    """--subset-size 0 was a ZeroDivisionError and --views 0 a matplotlib error; ``--parts parts_svm:v0001``
    was silently replaced by the latest version (an INFO line nobody sees)."""
    from PIL import Image

    from models.pose.estimator import PoseEstimator
    from training.plausibility import plausibility

    cams = [look_at([2.5 * np.cos(a), 2.5 * np.sin(a), 1.5], [0, 0, 1], size=(64, 48), name=f"c{k}")
            for k, a in enumerate(np.linspace(0, 2 * np.pi, 4, endpoint=False))]
    save_rig(tmp_path / "rig.json", cams)
    for c in cams:
        m = np.zeros((48, 64), np.uint8)
        m[10:40, 25:40] = 255
        Image.fromarray(m).save(tmp_path / f"{c.name}.png")
    args = (tmp_path / "rig.json", tmp_path, tmp_path / "out")
    for kw, msg in (({"subset_size": 0}, "--subset-size 0: expected at least 2"),
                    ({"subset_size": -2}, "--subset-size -2: expected at least 2"),
                    ({"views": 0}, "--views 0: expected at least 1")):
        with pytest.raises(ValueError, match=msg):
            plausibility(*args, **kw)
    seen = {}

    def fake_load(**kw):
        seen.update(kw)
        raise ValueError("stop here")

    monkeypatch.setattr(PoseEstimator, "load", staticmethod(fake_load))
    with pytest.raises(ValueError, match="stop here"):
        plausibility(*args, parts="parts_svm:v0001", orientation="linear")
    assert (seen["parts"], seen["orientation"]) == ("parts_svm:v0001", "orientation_linear:latest")


def test_pose_views_naming_an_unknown_camera_is_one_line_exit_2(tmp_path, capsys):
    cams = [look_at([2.5 * np.cos(a), 2.5 * np.sin(a), 1.5], [0, 0, 1], size=(64, 48), name=f"c{k}")
            for k, a in enumerate(np.linspace(0, 2 * np.pi, 4, endpoint=False))]
    save_rig(tmp_path / "rig.json", cams)
    base = ["pose", "--silhouettes", str(tmp_path), "--cameras", str(tmp_path / "rig.json"), "--out",
            str(tmp_path / "r.json"), "--artifacts", str(tmp_path / "none")]
    unknown = f"--views: {tmp_path / 'rig.json'} has no camera 'c7'; its cameras: c0, c1, c2, c3"
    for views, msg in (("c0,c7,c2", unknown),
                       ("c0,c0", "--views: expected distinct camera names CAM[,CAM...], found 'c0,c0'"),
                       ("c0,,c1", "--views: expected distinct camera names")):
        assert main([*base, "--views", views]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and msg in err, err
