"""Property-based tests (hypothesis, bounded) over pose inputs: any bytes, any pixels, any file names give
either a correct mask / pairing or a MaskError naming the file — never another exception, never a
pairing that is not by exact name."""

from __future__ import annotations

import io
import re

import numpy as np
import pytest
from PIL import Image

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from models.hull.silhouettes import MaskError, discover, read_mask  # noqa: E402
from models.offline.camera_rigs import default_rig  # noqa: E402

BOUNDED = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _png(arr, mode=None) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr, mode=mode).save(buf, format="PNG")
    return buf.getvalue()


_GOOD = _png(np.where(np.random.default_rng(0).random((24, 32)) < 0.3, 255, 0).astype(np.uint8))


@BOUNDED
@given(st.lists(st.tuples(st.integers(0, len(_GOOD) - 1), st.integers(0, 255)), min_size=1, max_size=4),
       st.integers(8, len(_GOOD)))
def test_mutated_png_is_a_mask_or_a_named_error(tmp_path_factory, edits, cut):
    data = bytearray(_GOOD)
    for pos, val in edits:
        data[pos] = val
    p = tmp_path_factory.mktemp("m") / "C1.png"
    p.write_bytes(bytes(data[:cut]))
    try:
        m = read_mask(p)
    except MaskError as e:
        assert str(e).startswith(str(p)) and "\n" not in str(e)
    else:
        # a change the checks cannot see must be one that leaves the pixels as they were
        assert m.dtype == bool and np.array_equal(m, read_mask_bytes(_GOOD))


def read_mask_bytes(data):
    return np.asarray(Image.open(io.BytesIO(data))) >= 128


@BOUNDED
@given(st.sampled_from(["L", "RGB", "RGBA"]), st.integers(1, 12), st.integers(1, 12), st.data())
def test_any_pixels_follow_the_documented_rule(tmp_path_factory, mode, h, w, data):
    ch = {"L": (), "RGB": (3,), "RGBA": (4,)}[mode]
    levels = data.draw(st.sampled_from([[0, 255], [0, 128, 255], list(range(256))]))
    n = h * w * (ch[0] if ch else 1)
    vals = data.draw(st.lists(st.sampled_from(levels), min_size=n, max_size=n))
    arr = np.array(vals, dtype=np.uint8).reshape((h, w) + ch)
    p = tmp_path_factory.mktemp("px") / "m.png"
    p.write_bytes(_png(arr, mode))
    if mode == "L":
        v = arr
    elif mode == "RGB":
        v = arr.max(-1)
    else:
        v = arr[..., 3] if arr[..., 3].min() < 255 else arr[..., :3].max(-1)
    grey = np.mean((v > 255 / 8) & (v < 7 * 255 / 8))
    try:
        m = read_mask(p)
    except MaskError as e:
        assert grey > 0.10 and "not a binary mask" in str(e)
    else:
        assert grey <= 0.10 and np.array_equal(m, v >= 128)


NAME = st.text(alphabet="Cc1234_-x", min_size=1, max_size=4)


@BOUNDED
@given(st.lists(NAME, min_size=1, max_size=7, unique=True))
def test_any_file_names_pair_by_exact_name_or_are_refused(tmp_path_factory, stems):
    cams = default_rig(8, 6)
    folder = tmp_path_factory.mktemp("names")
    for s in stems:
        (folder / f"{s}.png").write_bytes(_png(np.zeros((6, 8), np.uint8)))
    try:
        seq = discover(folder, cams)
    except MaskError as e:
        assert "\n" not in str(e)
        return
    for k in range(len(seq)):
        for cam, f in zip(cams, seq.files[k], strict=True):
            stem = f.stem
            assert stem == cam.name or re.fullmatch(re.escape(cam.name) + r"[_\-.]\d+", stem), (cam.name, stem)
