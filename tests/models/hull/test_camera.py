import json

import numpy as np
import pytest

from models.hull.camera import Camera, intrinsics, load_rig, look_at, save_rig
from models.offline.camera_rigs import default_rig, load_any, load_campus, load_h36m, load_shelf
from tests.shared_paths import requires_shared


def _cam(**kw):
    base = dict(name="c", K=intrinsics(500.0, 640, 480), R=np.eye(3), t=[0.0, 0.0, 2.0], width=640,
                height=480)
    base.update(kw)
    return Camera(**base)


def test_project_known_points_pinhole():
    cam = _cam()
    # camera at (0, 0, -2) looking along +Z world; principal point (319.5, 239.5)
    pts = np.array([[0.0, 0.0, 0.0], [0.4, 0.0, 0.0], [0.0, -0.2, 2.0]])
    uv = cam.project(pts)
    np.testing.assert_allclose(uv, [[319.5, 239.5], [319.5 + 100.0, 239.5], [319.5, 239.5 - 25.0]])
    np.testing.assert_allclose(cam.center, [0.0, 0.0, -2.0])


def test_project_behind_camera_is_nan():
    uv, z = _cam().project([[0.0, 0.0, -3.0]], return_depth=True)
    assert np.all(np.isnan(uv)) and z[0] < 0


def test_project_distortion_matches_opencv_formula():
    k1, k2, p1, p2, k3 = 0.1, -0.05, 0.002, -0.001, 0.01
    cam = _cam(dist=[k1, k2, p1, p2, k3])
    x, y = 0.3, -0.2  # normalised coordinates of the point (0.6, -0.4, 0) at depth 2
    r2 = x * x + y * y
    rad = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    np.testing.assert_allclose(cam.project([[0.6, -0.4, 0.0]])[0], [500 * xd + 319.5, 500 * yd + 239.5])


def test_look_at_conventions():
    cam = look_at([0.0, -4.0, 1.0], [0.0, 0.0, 1.0], size=(640, 480))
    # person's left (+X) appears on the image right for a camera in front (at -Y) of the person
    uv = cam.project([[0.0, 0.0, 1.0], [0.5, 0.0, 1.0], [0.0, 0.0, 1.5]])
    np.testing.assert_allclose(uv[0], [319.5, 239.5], atol=1e-9)
    assert uv[1, 0] > uv[0, 0]  # +X -> right
    assert uv[2, 1] < uv[0, 1]  # up -> smaller row
    np.testing.assert_allclose(cam.center, [0.0, -4.0, 1.0], atol=1e-12)


@pytest.mark.parametrize(
    "kw, field",
    [
        (dict(K=np.eye(2)), "K"),
        (dict(K=np.diag([-1.0, 1.0, 1.0])), "K"),
        (dict(R=np.diag([1.0, 1.0, -1.0])), "R"),
        (dict(R=np.ones((3, 3))), "R"),
        (dict(t=[0.0, np.nan, 1.0]), "t"),
        (dict(dist=[0.0] * 4), "dist"),
        (dict(width=0), "width"),
        (dict(height=2.5), "height"),
        (dict(name=""), "name"),
    ],
)
def test_camera_validation_names_field(kw, field):
    with pytest.raises(ValueError, match=field):
        _cam(**kw)


def test_rig_json_round_trip(tmp_path):
    cams = default_rig()
    cams[1] = Camera(cams[1].name, cams[1].K, cams[1].R, cams[1].t, [0.1, 0.0, 0.001, 0.0, 0.0], 640, 480)
    path = save_rig(tmp_path / "rigs" / "r.json", cams)
    assert json.loads(path.read_text())["format"] == "hullforge-rig/1"
    back = load_rig(path)
    assert [c.name for c in back] == [c.name for c in cams]
    pts = np.random.default_rng(0).uniform(-1, 1, (20, 3)) + [0, 0, 1]
    for a, b in zip(cams, back, strict=True):
        np.testing.assert_allclose(a.project(pts), b.project(pts), atol=1e-9)
        assert (a.width, a.height) == (b.width, b.height)
    assert load_any(path)[0].name == cams[0].name
    assert not list(path.parent.glob("*.tmp"))  # atomic write leaves no temp file


def test_rig_json_errors_name_file_and_field(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    with pytest.raises(ValueError, match="bad.json"):
        load_rig(p)
    p.write_text(json.dumps({"format": "other/9", "cameras": []}))
    with pytest.raises(ValueError, match="format"):
        load_rig(p)
    d = default_rig()[0].to_dict()
    d["R"] = [[1, 0], [0, 1]]
    p.write_text(json.dumps({"format": "hullforge-rig/1", "cameras": [d]}))
    with pytest.raises(ValueError, match=r"bad.json.*cameras\[0\].*'R'"):
        load_rig(p)
    d = default_rig()[0].to_dict()
    del d["width"]
    p.write_text(json.dumps({"format": "hullforge-rig/1", "cameras": [d]}))
    with pytest.raises(ValueError, match="width"):
        load_rig(p)
    with pytest.raises(ValueError, match="not found"):
        load_rig(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="unique"):
        save_rig(tmp_path / "dup.json", [default_rig()[0]] * 2)


def test_default_rig_sees_person_anywhere_in_capture_area():
    cams = default_rig()
    assert len(cams) == 4 and all((c.width, c.height) == (640, 480) for c in cams)
    assert all(abs(c.center[2] - 2.0) < 1e-9 for c in cams)
    # a 2 m tall, 0.6 m wide person standing at the centre and at the area's edge midpoints
    for x, y in [(0, 0), (1.0, 0), (0, -1.0), (-1.0, 0), (0, 1.0)]:
        box = np.array([[x + sx, y + sy, z] for sx in (-0.3, 0.3) for sy in (-0.3, 0.3) for z in (0.0, 2.0)])
        for c in cams:
            uv = c.project(box)
            assert np.all((uv >= -0.5) & (uv < [c.width - 0.5, c.height - 0.5])), (c.name, x, y)


def test_load_any_unknown():
    with pytest.raises(ValueError, match="not a known rig"):
        load_any("nope")


def _looks_at_origin(cams, tol_px):
    """Every camera sees the world origin region (capture centre at ~1 m height) in front of it."""
    for c in cams:
        uv, z = c.project([[0.0, 0.0, 1.0]], return_depth=True)
        assert z[0] > 1.0, c.name
        assert -tol_px <= uv[0, 0] < c.width + tol_px and -tol_px <= uv[0, 1] < c.height + tol_px, c.name


@requires_shared("cameras/h36m_4cam_videopose3d.json")
def test_h36m_loader():
    cams = load_h36m("S1")
    assert [c.name for c in cams] == ["54138969", "55011271", "58860488", "60457274"]
    assert (cams[0].width, cams[0].height) == (1000, 1002)
    np.testing.assert_allclose(cams[0].center, [1.8411070556640625, 4.95528466796875, 1.5634454345703125],
                               atol=1e-5)
    assert cams[0].dist[0] == pytest.approx(-0.20709891617298126)
    _looks_at_origin(cams, 0)
    with pytest.raises(ValueError, match="S2"):
        load_h36m("S2")  # empty in the source


@requires_shared("cameras/humaneva_I_C1C3_extrinsics_videopose3d.json")
def test_humaneva_loader():
    cams = load_any("humaneva:S2")
    assert [c.name for c in cams] == ["C1", "C2", "C3"]
    np.testing.assert_allclose(cams[0].center, [4.1129121, 0.6264929, 1.5452988], atol=1e-6)
    _looks_at_origin(cams, 0)


@requires_shared("cameras/shelf_5cam_voxelpose_calibration_shelf.json")
def test_shelf_campus_loaders():
    shelf = load_shelf()
    assert len(shelf) == 5 and (shelf[0].width, shelf[0].height) == (1032, 776)
    np.testing.assert_allclose(shelf[0].center, [-1.5864496077989998, -2.10946905869, 1.104209800652],
                               atol=1e-5)  # R is given to 6 digits
    campus = load_campus()
    assert len(campus) == 3 and campus[2].K[0, 0] > 0
    # VoxelPose: x_cam = R (X - T): the camera centre itself maps to the camera origin
    for c in shelf + campus:
        np.testing.assert_allclose(c.to_camera(c.center[None]), 0.0, atol=1e-5)


# ---------------------------------------------------------------- rig JSON attacks
def _rig_file(tmp_path, mutate, name="rig.json"):
    cams = [c.to_dict() for c in default_rig()]
    doc = {"format": "hullforge-rig/1", "cameras": cams}
    mutate(doc, cams[1])
    p = tmp_path / name
    p.write_text(json.dumps(doc))
    return p


def _set(key, value):
    def f(doc, cam):
        cam[key] = value
    return f


def _set_k(i, j, value):
    def f(doc, cam):
        cam["K"][i][j] = value
    return f


RIG_ATTACKS = {
    "focal_tiny": (_set_k(0, 0, 1e-300), r"cameras\[1\]: Camera 'C2': field 'K' needs focal lengths"),
    "focal_negative": (_set_k(1, 1, -500.0), r"field 'K' needs focal lengths"),
    "focal_huge": (_set_k(0, 0, 1e9), r"field 'K' needs focal lengths"),
    "principal_huge": (_set_k(0, 2, 1e300), r"field 'K' principal point"),
    "principal_nan": (_set_k(0, 2, float("nan")), r"field 'K' contains NaN"),
    "principal_1e6": (_set_k(1, 2, 1e6), r"Camera 'C2': field 'K' principal point \(\S+, 1e\+06\) must lie within "
                      r"the \d+ x \d+ image extended by its size"),
    "principal_negative": (_set_k(0, 2, -5000.0), r"field 'K' principal point \(-5000, "),
    "skew_2e6": (_set_k(0, 1, 2e6), r"field 'K' principal point and skew must be within \+-1e\+06"),
    "skew_large": (_set_k(0, 1, 5000.0), r"field 'K' skew K\[0,1\] = 5000 must be within \+-0.5 fx"),
    "distortion_1e6": (_set("dist", [1e6, 0, 0, 0, 0]), r"Camera 'C2': field 'dist'"),
    "tangential_big": (_set("dist", [0, 0, 5.0, 0, 0]), r"field 'dist'"),
    "dist_inf": (_set("dist", [0, float("inf"), 0, 0, 0]), r"field 'dist' contains NaN or inf"),
    "R_scaled": (_set("R", (2 * np.eye(3)).tolist()), r"field 'R' must be a rotation"),
    "R_reflection": (_set("R", np.diag([1.0, 1.0, -1.0]).tolist()), r"field 'R' must be a rotation"),
    "R_strings": (_set("R", [["1", "0", "0"], ["0", "1", "0"], ["0", "0", "1"]]), r"field 'R' is not numeric"),
    "t_huge_int": (_set("t", [10 ** 400, 0, 0]), r"field 't' is not numeric"),
    "t_far": (_set("t", [1e9, 0, 0]), r"field 't' must be within"),
    "width_zero": (_set("width", 0), r"field 'width' must be an integer in \[1, 16384\]"),
    "height_huge": (_set("height", 100000), r"field 'height' must be an integer"),
    "width_float": (_set("width", 640.5), r"field 'width' must be an integer"),
    "width_bool": (_set("width", True), r"field 'width' must be an integer"),
    "name_path": (_set("name", "../etc"), r"field 'name' must be a printable file-name-safe"),
    "name_empty": (_set("name", ""), r"field 'name' must be a non-empty string"),
    "name_number": (_set("name", 7), r"field 'name' must be a non-empty string"),
    "dist_typo": (lambda d, c: c.update(dsit=c.pop("dist")), r"unknown field 'dsit'"),
    "duplicate_names": (_set("name", "C1"), r"camera names must be unique, 'C1' appears twice"),
    "schema": (lambda d, c: d.update(format="hullforge-rig/2"), r"field 'format' must be 'hullforge-rig/1'"),
    "no_cameras": (lambda d, c: d.update(cameras=[]), r"field 'cameras' must be a non-empty list"),
    "cameras_not_list": (lambda d, c: d.update(cameras={"a": 1}), r"field 'cameras' must be a non-empty list"),
    "extra_top": (lambda d, c: d.update(camras=[]), r"unknown top-level field 'camras'"),
}


@pytest.mark.parametrize("attack", sorted(RIG_ATTACKS))
def test_rig_attack_refused_with_one_line(tmp_path, attack):
    from models.errors import HullforgeError

    mutate, pattern = RIG_ATTACKS[attack]
    p = _rig_file(tmp_path, mutate)
    with pytest.raises(HullforgeError, match=pattern) as info:
        load_rig(p)
    msg = str(info.value)
    assert msg.startswith(f"rig file {p}: ") and "\n" not in msg, msg


def test_rig_bytes_attacks(tmp_path):
    from models.errors import RigError

    p = tmp_path / "x.json"
    for data, pattern in ((b"\xff\xfe\x00garbage", "not UTF-8"), (b"[" * 100000, "not valid JSON|nested"),
                          (b"{\"format\": \"hullforge-rig/1\", \"cameras\": [[[[]]]]}", r"cameras\[0\]"),
                          (b"null", "field 'format'")):
        p.write_bytes(data)
        with pytest.raises(RigError, match=pattern):
            load_rig(p)
    with pytest.raises(RigError, match="cannot read"):
        load_rig(tmp_path)                                     # a folder


def test_rig_accepts_bom_and_mixed_image_sizes(tmp_path):
    """Human3.6M mixes 1000 x 1000 and 1000 x 1002 images in one rig: that stays allowed."""
    cams = default_rig()
    cams[2] = Camera("C3", intrinsics(560.0, 1000, 1002), cams[2].R, cams[2].t, width=1000, height=1002)
    p = save_rig(tmp_path / "mixed.json", cams)
    p.write_bytes(b"\xef\xbb\xbf" + p.read_bytes())
    back = load_rig(p)
    assert sorted({c.size for c in back}) == [(640, 480), (1000, 1002)]


def test_calibration_file_malformed_is_a_rig_error(tmp_path):
    from models.errors import RigError
    from models.offline.camera_rigs import load_humaneva

    p = tmp_path / "h36m.json"
    p.write_text(json.dumps({"intrinsics": [{"id": "54138969"}], "extrinsics_per_subject": {"S1": [
        {"camera_id": "54138969", "R_world_to_cam": np.eye(3).tolist(), "t_world_to_cam_m": [0, 0, 0],
         "camera_center_world_mm": [0, 0, 0], "orientation_quat_wxyz_cam_to_world": [1, 0, 0, 0]}]}}))
    with pytest.raises(RigError, match=r"h36m\.json: .*malformed \(missing field 'focal_length'\)"):
        load_h36m("S1", path=p)
    p.write_text(json.dumps({"intrinsics": 5, "extrinsics_per_subject": {}}))
    with pytest.raises(RigError, match=r"h36m\.json: top level: malformed"):
        load_humaneva("S1", path=p)
    p.write_text(json.dumps({"0": {"R": np.eye(3).tolist(), "T": [0, 0, 1], "fx": "a", "fy": 1, "cx": 0,
                                   "cy": 0}}))
    with pytest.raises(RigError, match=r"h36m\.json: top level: malformed"):
        load_shelf(p)


def test_a_rig_number_of_5000_digits_is_one_rig_error_naming_the_file(tmp_path):
    from models.hull.camera import RigError, load_rig, look_at, save_rig

    path = tmp_path / "rig.json"
    save_rig(path, [look_at([3.0, 0.0, 1.0], [0.0, 0.0, 1.0])])
    text = path.read_text()
    path.write_text(text.replace('"width": 640', '"width": 1' + "0" * 5000, 1))
    assert path.read_text() != text
    with pytest.raises(RigError, match=r"rig file .*rig\.json: not valid JSON"):
        load_rig(path)
