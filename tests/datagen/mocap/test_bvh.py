"""BVH parser: a tiny file written here, located errors, the directory loader, channel orders."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from datagen.mocap.bvh import BvhError, load_bvh, load_bvh_dir
from tests.shared_paths import SHARED, requires_shared

CMU = SHARED / "mocap" / "cmu"


def tiny_bvh(frames, order="Zrotation Yrotation Xrotation", n_frames=None, frame_time="0.0333333"):
    """Root (6 channels) -> Chest (3) -> End Site, and a Leg (3) with an End Site. 12 channels."""
    head = f"""HIERARCHY
ROOT Hips
{{
  OFFSET 0.0 0.0 0.0
  CHANNELS 6 Xposition Yposition Zposition {order}
  JOINT Chest
  {{
    OFFSET 0.0 10.0 0.0
    CHANNELS 3 {order}
    End Site
    {{
      OFFSET 0.0 5.0 0.0
    }}
  }}
  JOINT Leg
  {{
    OFFSET 2.0 -1.0 0.0
    CHANNELS 3 {order}
    End Site
    {{
      OFFSET 0.0 -8.0 0.0
    }}
  }}
}}
MOTION
Frames: {len(frames) if n_frames is None else n_frames}
Frame Time: {frame_time}
"""
    return head + "".join(" ".join(str(v) for v in row) + "\n" for row in frames)


def write(tmp_path, text, name="t.bvh"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_tiny_file_parses(tmp_path):
    rows = [[1, 2, 3, 0, 0, 0, 0, 0, 0, 0, 0, 0], [4, 5, 6, 90, 0, 0, 0, 0, 0, 0, 0, 45]]
    m = load_bvh(write(tmp_path, tiny_bvh(rows)))
    assert m.joints == ["Hips", "Chest", "Leg"]
    assert list(m.parents) == [-1, 0, 0]
    assert m.channels[0] == ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")
    assert [list(c) for c in m.channel_index] == [[0, 1, 2, 3, 4, 5], [6, 7, 8], [9, 10, 11]]
    np.testing.assert_allclose(m.offsets[2], [2, -1, 0])
    np.testing.assert_allclose(m.end_sites[1], [0, 5, 0])
    assert m.frames.shape == (2, 12) and m.n_frames_declared == 2
    assert m.fps == pytest.approx(30.0, rel=1e-5)
    np.testing.assert_allclose(m.root_positions(), [[1, 2, 3], [4, 5, 6]])
    R = m.local_rotations()
    assert R.shape == (2, 3, 3, 3)
    # frame 1: root Zrotation 90 deg; chest offset (0, 10, 0) -> (-10, 0, 0) from the root
    G, P = m.forward_kinematics()
    np.testing.assert_allclose(P[1, 1], [4 - 10, 5, 6], atol=1e-9)
    # Leg Xrotation 45 under root Z 90
    np.testing.assert_allclose(G[1, 2], R[1, 0] @ Rotation.from_euler("x", 45, degrees=True).as_matrix(),
                               atol=1e-12)


def test_max_frames_reads_only_the_first(tmp_path):
    rows = [[0] * 12 for _ in range(5)]
    m = load_bvh(write(tmp_path, tiny_bvh(rows)), max_frames=2)
    assert m.n_frames == 2 and m.n_frames_declared == 5


def test_channel_order_zxy_equals_xyz_of_same_rotation(tmp_path):
    rng = np.random.default_rng(0)
    rots = Rotation.from_rotvec(rng.normal(size=(4, 3)) * 0.8)
    xyz = rots.as_euler("XYZ", degrees=True)             # intrinsic X, then Y, then Z
    zxy = rots.as_euler("ZXY", degrees=True)             # as listed: Z, X, Y

    def rows(e):
        # the file lists the channels in the Euler sequence's order, so the angles go in as they come
        return [[0, 0, 0, *e[k], *e[k], *e[k]] for k in range(len(e))]

    a = load_bvh(write(tmp_path, tiny_bvh(rows(xyz), order="Xrotation Yrotation Zrotation"), "a.bvh"))
    b = load_bvh(write(tmp_path, tiny_bvh(rows(zxy), order="Zrotation Xrotation Yrotation"), "b.bvh"))
    np.testing.assert_allclose(a.local_rotations(), b.local_rotations(), atol=1e-9)
    np.testing.assert_allclose(a.local_rotations()[:, 0], rots.as_matrix(), atol=1e-9)
    np.testing.assert_allclose(a.forward_kinematics()[1], b.forward_kinematics()[1], atol=1e-9)


def test_truncated_file_names_file_and_line(tmp_path):
    rows = [[0] * 12 for _ in range(3)]
    p = write(tmp_path, tiny_bvh(rows, n_frames=5), "trunc.bvh")
    with pytest.raises(BvhError, match=r"trunc\.bvh:\d+: truncated: header declares 5 frames, file holds 3"):
        load_bvh(p)
    text = tiny_bvh(rows)
    cut = text[: text.index("MOTION") - 10]                    # hierarchy cut off mid-way
    with pytest.raises(BvhError, match=r"cut\.bvh:\d+: file ends early"):
        load_bvh(write(tmp_path, cut, "cut.bvh"))


def test_wrong_channel_count_names_line(tmp_path):
    rows = [[0] * 12, [0] * 11, [0] * 12]
    text = tiny_bvh(rows)
    line = text.splitlines().index(" ".join(["0"] * 11)) + 1
    with pytest.raises(BvhError, match=rf"bad\.bvh:{line}: frame 1: expected 12 channel values, found 11"):
        load_bvh(write(tmp_path, text, "bad.bvh"))


def test_nan_and_junk_name_line(tmp_path):
    rows = [[0] * 12, [0] * 11 + ["nan"]]
    text = tiny_bvh(rows)
    line = len(text.splitlines())
    with pytest.raises(BvhError, match=rf"nan\.bvh:{line}: frame 1: non-finite"):
        load_bvh(write(tmp_path, text, "nan.bvh"))
    rows = [[0] * 12, [0] * 11 + ["abc"]]
    with pytest.raises(BvhError, match=rf"junk\.bvh:{line}: expected 12 numbers for frame 1"):
        load_bvh(write(tmp_path, tiny_bvh(rows), "junk.bvh"))


def test_unknown_token_and_channel(tmp_path):
    text = tiny_bvh([[0] * 12]).replace("JOINT Leg", "BONE Leg")
    line = text.splitlines().index("  BONE Leg") + 1
    with pytest.raises(BvhError, match=rf"tok\.bvh:{line}: unknown token 'BONE'"):
        load_bvh(write(tmp_path, text, "tok.bvh"))
    text = tiny_bvh([[0] * 12]).replace("CHANNELS 3 Zrotation", "CHANNELS 3 Wrotation", 1)
    with pytest.raises(BvhError, match=r"ch\.bvh:\d+: unknown channel 'Wrotation'"):
        load_bvh(write(tmp_path, text, "ch.bvh"))
    text = tiny_bvh([[0] * 12]).replace("OFFSET 2.0 -1.0 0.0", "OFFSET 2.0 -1.0")
    with pytest.raises(BvhError, match=r"off\.bvh:\d+: expected 3 numbers for OFFSET"):
        load_bvh(write(tmp_path, text, "off.bvh"))


def test_dir_loader_continues_past_bad_file(tmp_path):
    write(tmp_path, tiny_bvh([[0] * 12]), "a_good.bvh")
    write(tmp_path, tiny_bvh([[0] * 11]), "b_bad.bvh")
    write(tmp_path, tiny_bvh([[0] * 12, [1] * 12]), "c_good.bvh")
    motions, errors = load_bvh_dir(tmp_path)
    assert [m.n_frames for m in motions] == [1, 2]
    assert len(errors) == 1 and "b_bad.bvh" in str(errors[0]) and errors[0].line is not None


@requires_shared("mocap/cmu")
def test_real_files_parse_and_crlf():
    m = load_bvh(CMU / "mb_modified" / "02_01.bvh", max_frames=50)      # CRLF line ends
    assert len(m.joints) == 31 and m.frames.shape == (50, 96) and m.n_frames_declared == 343
    d = load_bvh(CMU / "daz_verbatim" / "05_01.bvh", max_frames=5)
    assert len(d.joints) == 43 and d.frames.shape == (5, 132)
    assert d.channels[1] == ("Zrotation", "Xrotation", "Yrotation")


# ---------------------------------------------------------------- attacks, each a one-line BvhError
ROWS = [[0] * 12, [1] * 12]


def _refused(tmp_path, text, pattern, name="x.bvh"):
    with pytest.raises(BvhError, match=pattern) as info:
        load_bvh(write(tmp_path, text, name))
    assert isinstance(info.value, ValueError) and "\n" not in str(info.value)
    assert name in str(info.value)
    return info.value


def test_end_site_before_root_brace(tmp_path):
    text = tiny_bvh(ROWS).replace("ROOT Hips\n{", "ROOT Hips\nEnd Site\n{", 1)
    e = _refused(tmp_path, text, r"x\.bvh:3: expected '\{' after joint 'Hips', found 'End Site'")
    assert e.line == 3
    text = tiny_bvh(ROWS).replace("MOTION", "End Site\n{\nOFFSET 0 1 0\n}\nMOTION")
    _refused(tmp_path, text, r"x\.bvh:\d+: expected MOTION after the hierarchy")


def test_end_site_and_joint_misplaced(tmp_path):
    text = tiny_bvh(ROWS).replace("      OFFSET 0.0 5.0 0.0", "      JOINT Nose\n      {\n      }", 1)
    _refused(tmp_path, text, r"x\.bvh:\d+: expected 'JOINT <name>' inside a joint \(not an End Site\)")
    text = tiny_bvh(ROWS).replace("  JOINT Chest\n  {\n", "  JOINT Chest\n  OFFSET 1 1 1\n  {\n", 1)
    _refused(tmp_path, text, r"x\.bvh:\d+: expected '\{' after joint 'Chest', found 'OFFSET 1 1 1'")


def test_all_zero_offsets_refused_before_retargeting(tmp_path):
    import re

    text = re.sub(r"OFFSET [^\n]*", "OFFSET 0 0 0", tiny_bvh(ROWS))
    _refused(tmp_path, text, r"x\.bvh: field 'OFFSET': every joint OFFSET is zero")
    flat = tiny_bvh(ROWS).replace("-1.0 0.0", "1.0 0.0").replace("0.0 -8.0 0.0", "3.0 0.0 0.0")
    _refused(tmp_path, flat, r"the rest skeleton has no height")     # root is the lowest joint


def test_duplicate_channels_line_refused(tmp_path):
    order = "Zrotation Yrotation Xrotation"
    text = tiny_bvh(ROWS).replace(f"    CHANNELS 3 {order}\n", f"    CHANNELS 3 {order}\n    CHANNELS 3 {order}\n", 1)
    _refused(tmp_path, text, r"x\.bvh:\d+: second CHANNELS line in joint 'Chest'")
    text = tiny_bvh(ROWS, order="Zrotation Zrotation Xrotation")
    _refused(tmp_path, text, r"channel listed twice in joint 'Hips'")
    text = tiny_bvh(ROWS).replace("    OFFSET 0.0 10.0 0.0\n", "    OFFSET 0.0 10.0 0.0\n    OFFSET 0.0 9.0 0.0\n")
    _refused(tmp_path, text, r"second OFFSET in joint 'Chest'")


@pytest.mark.parametrize("frames", ["-5", "0", "100000000000", "5.0"])
def test_bad_frame_count(tmp_path, frames):
    _refused(tmp_path, tiny_bvh(ROWS, n_frames=frames), r"x\.bvh:\d+: (field 'Frames'|expected an integer)")


@pytest.mark.parametrize("ft", ["1e-300", "0", "-0.01", "1e300", "inf", "nan", "11"])
def test_bad_frame_time(tmp_path, ft):
    _refused(tmp_path, tiny_bvh(ROWS, frame_time=ft), r"x\.bvh:\d+: (field 'Frame Time'|expected a positive)")


def test_more_frame_lines_than_declared(tmp_path):
    text = tiny_bvh(ROWS, n_frames=1)
    _refused(tmp_path, text, r"x\.bvh:\d+: header declares 1 frames but the file holds more")
    assert load_bvh(write(tmp_path, text), max_frames=1).n_frames == 1   # a prefix read is fine


def test_duplicate_joint_names(tmp_path):
    _refused(tmp_path, tiny_bvh(ROWS).replace("JOINT Leg", "JOINT Chest"),
             r"x\.bvh:\d+: duplicate joint name 'Chest'")


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "1e300", "2e6"])
def test_non_finite_and_huge_numbers(tmp_path, value):
    rows = [[0] * 12, [0] * 5 + [value] + [0] * 6]
    _refused(tmp_path, tiny_bvh(rows), r"x\.bvh:\d+: (frame 1|expected 12 numbers|value out of range)")
    text = tiny_bvh(ROWS).replace("OFFSET 2.0 -1.0 0.0", f"OFFSET 2.0 {value} 0.0")
    _refused(tmp_path, text, r"x\.bvh:\d+: (non-finite value in OFFSET|value out of range in OFFSET)")


def test_utf8_bom_accepted(tmp_path):
    p = tmp_path / "bom.bvh"
    p.write_bytes(b"\xef\xbb\xbf" + tiny_bvh(ROWS).encode())
    assert load_bvh(p).joints == ["Hips", "Chest", "Leg"]


def test_bad_file_in_folder_is_reported_and_skipped(tmp_path):
    """One bad BVH (any of the attacks) must not stop a folder load (the dataset build)."""
    import re

    write(tmp_path, tiny_bvh(ROWS), "a_good.bvh")
    write(tmp_path, tiny_bvh(ROWS).replace("ROOT Hips\n{", "ROOT Hips\nEnd Site\n{", 1), "b_endsite.bvh")
    write(tmp_path, re.sub(r"OFFSET [^\n]*", "OFFSET 0 0 0", tiny_bvh(ROWS)), "c_zero.bvh")
    write(tmp_path, tiny_bvh(ROWS, n_frames="-5"), "d_neg.bvh")
    (tmp_path / "e_dir.bvh").mkdir()
    motions, errors = load_bvh_dir(tmp_path)
    assert [m.path.rsplit("/", 1)[-1] for m in motions] == ["a_good.bvh"]
    assert sorted(str(e).split(":")[0].rsplit("/", 1)[-1] for e in errors) == \
        ["b_endsite.bvh", "c_zero.bvh", "d_neg.bvh", "e_dir.bvh"]


@pytest.mark.parametrize("sep", ["\f", "\v", "\x1c", "\x1d", "\x1e", "\x85", "\u2028", "\u2029"])
def test_line_numbers_count_line_ends_only(tmp_path, sep):
    """A form feed, U+2028, U+0085 or \\x1c inside (or alone on) a line is whitespace, not a line end, so
    errors name the line an editor shows."""
    rows = [[0] * 12 for _ in range(4)]
    text = tiny_bvh(rows).replace("OFFSET 2.0 -1.0 0.0", f"OFFSET 2.0{sep}-1.0 0.0", 1)
    text = text.replace("MOTION\n", f"MOTION\n{sep}\n", 1)            # a line holding only the character
    ok = load_bvh(write(tmp_path, text, "ok.bvh"))
    np.testing.assert_array_equal(ok.offsets[2], [2.0, -1.0, 0.0])
    lines = text.split("\n")
    bad = lines.index(" ".join(["0"] * 12), lines.index("Frame Time: 0.0333333")) + 2   # the second frame line
    lines[bad - 1] = " ".join(["0"] * 11)
    for end in ("\n", "\r\n", "\r"):
        with pytest.raises(BvhError, match=rf"bad\.bvh:{bad}: frame 1: expected 12 channel values, found 11$"):
            load_bvh(write(tmp_path, end.join(lines), "bad.bvh"))


def test_memory_is_about_the_frames_not_the_text(tmp_path):
    """Peak RSS growth while parsing a 200k-frame file stays under 4x the file size (the frames array is
    ~1x: the text is parsed a block at a time)."""
    import subprocess
    import sys

    from tests.shared_paths import REPO

    rng = np.random.default_rng(0)
    p = tmp_path / "long.bvh"
    with open(p, "w") as f:
        f.write(tiny_bvh([], n_frames=200_000))
        for _ in range(20):
            f.write("".join(" ".join(f"{v:.4f}" for v in row) + "\n" for row in rng.uniform(-90, 90, (10_000, 12))))
    code = f"""
import resource
from datagen.mocap.bvh import load_bvh
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
m = load_bvh({str(p)!r})
assert m.frames.shape == (200_000, 12)
print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) * 1024)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         cwd=str(REPO), env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr[-2000:]
    growth, size = int(out.stdout.strip()), p.stat().st_size
    assert growth < 4 * size, (growth, size)


def test_a_line_longer_than_the_limit_is_refused_before_splitting(tmp_path):
    from datagen.mocap.bvh import MAX_LINE_CHARS

    text = tiny_bvh([[0] * 12, [0] * 12])
    lines = text.split("\n")
    k = lines.index("Frame Time: 0.0333333") + 2
    lines[k - 1] = "0 " * (MAX_LINE_CHARS // 2 + 1)
    with pytest.raises(BvhError, match=rf"long\.bvh:{k}: line longer than {MAX_LINE_CHARS} characters"):
        load_bvh(write(tmp_path, "\n".join(lines), "long.bvh"))
