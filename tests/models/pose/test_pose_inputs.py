"""Pose inputs: masks are binary (documented threshold) or refused, corrupt files are named, inverted or
empty silhouettes are refused before carving, and masks pair with cameras by exact name or a mapping."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from PIL import Image

from models.hull.silhouettes import (
    MaskError,
    check_hull,
    check_masks,
    discover,
    parse_camera_map,
    parse_frames,
    read_mask,
)
from models.hull.voxels import VoxelGrid
from models.offline.camera_rigs import default_rig

W, H = 64, 48


def _disk(w=W, h=H, r=10):
    v, u = np.mgrid[:h, :w]
    return (u - w / 2) ** 2 + (v - h / 2) ** 2 < r**2


def _save(path, arr, mode=None):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(arr, mode=mode).save(path)
    return path


def test_grey_rgb_and_bilevel_masks_follow_the_threshold(tmp_path):
    d = _disk()
    g = np.where(d, 200, 20).astype(np.uint8)              # 200 >= 128 silhouette, 20 < 128 background
    assert np.array_equal(read_mask(_save(tmp_path / "g.png", g)), d)
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[d] = (255, 0, 0)                                    # red on black: the brightest channel counts
    assert np.array_equal(read_mask(_save(tmp_path / "rgb.png", rgb)), d)
    Image.fromarray(d).convert("1").save(tmp_path / "b.png")
    assert np.array_equal(read_mask(tmp_path / "b.png"), d)
    g16 = np.where(d, 60000, 100).astype(np.uint16)
    Image.fromarray(g16).save(tmp_path / "g16.png")
    assert np.array_equal(read_mask(tmp_path / "g16.png"), d)
    Image.fromarray(g).convert("P").save(tmp_path / "p.png")
    assert np.array_equal(read_mask(tmp_path / "p.png"), d)


def test_rgba_alpha_decides_unless_opaque(tmp_path):
    d = _disk()
    white_everywhere = np.full((H, W, 4), 255, np.uint8)
    white_everywhere[..., 3] = np.where(d, 255, 0)          # cut-out: alpha is the mask
    assert np.array_equal(read_mask(_save(tmp_path / "cut.png", white_everywhere)), d)
    opaque = np.zeros((H, W, 4), np.uint8)
    opaque[..., 3] = 255
    opaque[d, :3] = 255                                     # opaque: judged by its colour
    assert np.array_equal(read_mask(_save(tmp_path / "opaque.png", opaque)), d)


def test_antialiased_edges_pass_but_a_photo_is_not_a_mask(tmp_path):
    from scipy.ndimage import gaussian_filter

    d = _disk(160, 120, r=30)
    soft = (gaussian_filter(d.astype(float), 1.0) * 255).astype(np.uint8)
    assert abs(int(read_mask(_save(tmp_path / "soft.png", soft)).sum()) - int(d.sum())) < 20
    photo = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    with pytest.raises(MaskError, match=r"photo\.png: not a binary mask"):
        read_mask(_save(tmp_path / "photo.png", photo))


def test_corrupt_files_give_one_line_errors_naming_them(tmp_path):
    good = _save(tmp_path / "good.png", (_disk() * 255).astype(np.uint8)).read_bytes()
    idat = good.index(b"IDAT")
    flipped = bytearray(good)
    flipped[idat + 10] ^= 0x01                              # one bit in the compressed pixels
    cases = {"flip.png": bytes(flipped), "trunc.png": good[: len(good) // 2], "text.png": b"hello world",
             "empty.png": b"", "noend.png": good[: good.index(b"IEND") - 4]}
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(MaskError) as e:
            read_mask(tmp_path / name)
        msg = str(e.value)
        assert msg.startswith(str(tmp_path / name)) and "\n" not in msg, msg
    with pytest.raises(MaskError, match="CRC mismatch"):
        read_mask(tmp_path / "flip.png")
    with pytest.raises(MaskError, match="cannot read"):
        read_mask(tmp_path / "missing.png")


def test_empty_full_and_inverted_silhouettes_are_refused():
    d = _disk()
    check_masks([d], ["ok.png"])
    for m, name in ((np.zeros_like(d), "black.png"), (np.ones_like(d), "white.png"), (~d, "inverted.png")):
        with pytest.raises(MaskError, match=f"{name}: silhouettes look inverted or empty"):
            check_masks([d, m], ["ok.png", name])


def test_check_hull_refuses_a_hull_that_fills_or_spans_the_volume():
    lo, hi = np.zeros(3), np.array([1.0, 1.0, 1.0])
    n = 10
    all_ijk = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)
    body = all_ijk[(np.abs(all_ijk[:, 0] - 4.5) < 2) & (np.abs(all_ijk[:, 1] - 4.5) < 2)]   # a column
    check_hull(VoxelGrid(lo, 0.1, body), (lo, hi), 0.1)
    with pytest.raises(MaskError, match="fills 100 %"):
        check_hull(VoxelGrid(lo, 0.1, all_ijk), (lo, hi), 0.1)
    slab = all_ijk[all_ijk[:, 2] == 9]                                                       # wall to wall
    with pytest.raises(MaskError, match="touches all four side walls"):
        check_hull(VoxelGrid(lo, 0.1, slab), (lo, hi), 0.1, where="frame 3")


def test_inverted_masks_of_a_real_rig_are_refused_after_carving():
    """The hull of inverted (background) silhouettes: what the check exists for."""
    from models.hull.carve import DEFAULT_BOUNDS, carve

    cams = default_rig(80, 60, f=70.0)
    inv = [np.ones((60, 80), bool) for _ in cams]
    for m in inv:
        m[20:45, 35:45] = False                             # the "person" is the hole
    hull = carve(inv, cams, leaf_size=0.05)
    with pytest.raises(MaskError, match="inverted or empty"):
        check_hull(hull, DEFAULT_BOUNDS, 0.05)


def _folder(tmp_path, names):
    for n in names:
        _save(tmp_path / n, (_disk() * 255).astype(np.uint8))
    return tmp_path


def test_pairing_is_exact_and_never_by_order(tmp_path):
    cams = default_rig(W, H)
    names = [c.name for c in cams]
    seq = discover(_folder(tmp_path / "ok", [f"{n}.png" for n in names]), cams)
    assert seq.layout == "single" and seq.names(0) == [f"{n}.png" for n in names]
    # C2.png renamed c2.png: refused, naming the camera and the file (used to re-pair every camera)
    renamed = _folder(tmp_path / "renamed", [f"{n}.png" if n != "C2" else "c2.png" for n in names])
    with pytest.raises(MaskError, match=r"no mask for camera\(s\) C2; unmatched .*c2\.png"):
        discover(renamed, cams)
    seq = discover(renamed, cams, camera_map="C2=c2")
    assert seq.names(0)[1] == "c2.png"


def test_extra_files_are_ignored_with_a_warning(tmp_path, caplog):
    cams = default_rig(W, H)
    folder = _folder(tmp_path, [f"{c.name}.png" for c in cams] + ["result.png"])
    with caplog.at_level(logging.WARNING):
        seq = discover(folder, cams)
    assert seq.ignored == ["result.png"] and "result.png" in caplog.text


def test_camera_map_from_json_like_the_real_capture(tmp_path):
    """Names like the Tsinghua capture's (camera i -> lkB_000<i>_segmented.png)."""
    import json

    cams = default_rig(W, H)
    mapping = {c.name: f"lkB_000{i}_segmented" for i, c in enumerate(cams)}
    folder = _folder(tmp_path / "m", [f"{v}.png" for v in mapping.values()])
    (tmp_path / "map.json").write_text(json.dumps(mapping))
    seq = discover(folder, cams, camera_map=str(tmp_path / "map.json"))
    assert seq.names(0) == [f"{v}.png" for v in mapping.values()]
    with pytest.raises(MaskError, match="does not have"):
        discover(folder, cams, camera_map={"C9": "x"})
    with pytest.raises(MaskError, match="plain file stem"):
        parse_camera_map("C1=../x")
    with pytest.raises(MaskError, match="same name"):
        parse_camera_map("C1=a,C2=a")


def test_sequence_layouts_frames_and_gaps(tmp_path):
    cams = default_rig(W, H)
    names = [c.name for c in cams]
    flat = _folder(tmp_path / "flat", [f"{n}_{f:06d}.png" for n in names for f in range(10, 20)])
    seq = discover(flat, cams, frames=parse_frames("12:18:2"))
    assert seq.layout == "flat" and seq.frames == [12, 14, 16]
    assert seq.names(1) == [f"{n}_000014.png" for n in names]
    dirs = _folder(tmp_path / "dirs", [f"{n}/img{f}.png" for n in names for f in (3, 4, 5)])
    seq = discover(dirs, cams)
    assert seq.layout == "folders" and seq.frames == [3, 4, 5] and seq.names(0)[0] == "C1/img3.png"
    (dirs / "C3" / "img4.png").unlink()
    with pytest.raises(MaskError, match=r"camera C3 has no mask for frame\(s\) 4"):
        discover(dirs, cams)
    _folder(dirs, ["C1/img03.png"])
    with pytest.raises(MaskError, match="frame 3 of C1 appears twice"):
        discover(dirs, cams)
    with pytest.raises(MaskError, match="START:STOP"):
        parse_frames("5")
    with pytest.raises(MaskError, match="no frame in the requested range"):
        discover(flat, cams, frames=(50, 60, 1))


def test_mask_size_must_match_the_camera(tmp_path):
    cams = default_rig(W + 1, H)
    seq = discover(_folder(tmp_path, [f"{c.name}.png" for c in cams]), cams)
    with pytest.raises(MaskError, match=r"C1\.png: image is 64 x 48, camera 'C1' expects 65 x 48"):
        seq.read(0)


def _png(w, h, rows: bytes, depth=8, ctype=0, interlace=0, split=1) -> bytes:
    """A PNG written by hand (whole chunks, good CRCs) with exactly the raw scanline bytes given."""
    import struct
    import zlib

    def chunk(t, d):
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))

    z = zlib.compress(rows)
    parts = [z[i * len(z) // split:(i + 1) * len(z) // split] for i in range(split)]
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, depth, ctype, 0, 0, interlace))
            + b"".join(chunk(b"IDAT", p) for p in parts) + chunk(b"IEND", b""))


def test_a_png_whose_image_data_ends_early_is_refused_not_read_as_black_rows(tmp_path):
    """Pillow decodes a zlib stream that stops after half the rows and leaves the rest black."""
    w, h = 30, 40
    row = b"\x00" + b"\x00" * 10 + b"\xff" * 10 + b"\x00" * 10
    (tmp_path / "whole.png").write_bytes(_png(w, h, row * h, split=3))
    assert read_mask(tmp_path / "whole.png").sum() == 10 * h
    (tmp_path / "half.png").write_bytes(_png(w, h, row * (h // 2)))
    with pytest.raises(MaskError, match=r"half.png: corrupt PNG: image data holds 620 bytes, the 30 x 40 header "
                                        r"needs 1240"):
        read_mask(tmp_path / "half.png")
    (tmp_path / "long.png").write_bytes(_png(w, h, row * (h + 1)))
    with pytest.raises(MaskError, match="more than"):
        read_mask(tmp_path / "long.png")
    # Adam7 interlacing: seven passes of smaller rows (1-bit grey, all white)
    w, h = 13, 11
    passes = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2))
    def ceil(a, b):
        return -(-a // b)

    rows = [b"\x00" + b"\xff" * ceil(ceil(w - x0, dx), 8) for x0, y0, dx, dy in passes for _ in range(ceil(h - y0, dy))]
    (tmp_path / "adam7.png").write_bytes(_png(w, h, b"".join(rows), depth=1, interlace=1))
    assert read_mask(tmp_path / "adam7.png").all()
    (tmp_path / "adam7_short.png").write_bytes(_png(w, h, b"".join(rows[:-2]), depth=1, interlace=1))
    with pytest.raises(MaskError, match="adam7_short.png: corrupt PNG: image data"):
        read_mask(tmp_path / "adam7_short.png")


def test_runtime_settings_are_checked_naming_the_field():
    """A pose_runtime dict with NaN / absurd values is refused up front, not inside carving or mean-shift."""
    from models.pose.estimator import PoseEstimator, PoseSettings

    defaults = PoseSettings().to_dict()
    PoseSettings.from_dict(defaults)
    PoseSettings.from_dict(dict(defaults, bounds=[[-2, -2, 0], [2, 2, 2.3]], yaw_continuity=0.5, min_prob=[0.1] * 31))
    bad = {"voxel_size": 1e-9, "bandwidths": [0.065] * 30, "root_offset": [0, float("nan"), 0],
           "part_offsets": "x", "bounds": [[2, 2, 2], [-2, -2, 0]], "subject_frames": 2.5, "yaw_continuity": -1,
           "min_prob": [1.5] * 31}
    for key, value in bad.items():
        with pytest.raises(ValueError, match=f"artifact pose_runtime v0009: field '{key}'"):
            PoseSettings.from_dict(dict(defaults, **{key: value}), "artifact pose_runtime v0009")
        with pytest.raises(ValueError, match=f"runtime settings: field '{key}'"):
            PoseEstimator(None, None, None, runtime={key: value})     # refused before the prior is used
    with pytest.raises(ValueError, match="expected a dict"):
        PoseEstimator(None, None, None, runtime=[1, 2])


def test_a_reference_estimator_stays_on_the_reference_path_after_set_subject(body_model):
    from models.fit.skeleton_fit import SkeletonPrior
    from models.pose.estimator import PoseEstimator

    est = PoseEstimator(object(), object(), SkeletonPrior.from_body(body_model), reference=True)
    assert est._fitter.reference
    est.set_subject(np.zeros(body_model.n_components))
    assert est._fitter.reference and not est._fitter._compiled_lm()
