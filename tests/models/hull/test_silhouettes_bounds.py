"""Mask images are sized from their header before anything is decoded or inflated."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
from PIL import Image

from models.hull import silhouettes
from models.hull.camera import look_at, save_rig
from models.hull.silhouettes import MaskError, read_mask, read_silhouettes


def _chunk(t: bytes, d: bytes) -> bytes:
    return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))


def _zero_png(path, w: int, h: int) -> None:
    """A valid all-transparent RGBA PNG of w x h, compressed row by row (never held decoded)."""
    z, row = zlib.compressobj(9), b"\0" * (1 + 4 * w)
    data = b"".join([z.compress(row) for _ in range(h)] + [z.flush()])
    path.write_bytes(silhouettes.PNG_SIGNATURE + _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 6, 0, 0, 0))
                     + _chunk(b"IDAT", data) + _chunk(b"IEND", b""))


def _no_decoding(monkeypatch):
    monkeypatch.setattr(Image.Image, "load", lambda self: pytest.fail("decoded"))
    monkeypatch.setattr(silhouettes, "_check_png_rows", lambda *a: pytest.fail("inflated"))


def test_a_13000_pixel_png_is_refused_from_its_header(tmp_path, monkeypatch):
    _no_decoding(monkeypatch)
    (tmp_path / "masks").mkdir()
    _zero_png(tmp_path / "masks" / "C1.png", 13000, 13000)
    assert (tmp_path / "masks" / "C1.png").stat().st_size < 1_000_000
    save_rig(tmp_path / "rig.json", [look_at((3, 0, 1), (0, 0, 1), name="C1", size=(160, 120))])
    with pytest.raises(MaskError, match=r"masks/C1\.png: image is 13000 x 13000, camera 'C1' expects 160 x 120$"):
        read_silhouettes(tmp_path / "masks", tmp_path / "rig.json")
    with pytest.raises(MaskError, match=r"C1\.png: image is 13000 x 13000, more than 67108864 pixels$"):
        read_mask(tmp_path / "masks" / "C1.png")          # no camera: the pixel cap


def test_other_formats_are_sized_before_decoding(tmp_path, monkeypatch):
    Image.fromarray(np.zeros((120, 161), np.uint8)).save(tmp_path / "C1.bmp")
    _no_decoding(monkeypatch)
    with pytest.raises(MaskError, match=r"C1\.bmp: image is 161 x 120, the camera expects 160 x 120$"):
        read_mask(tmp_path / "C1.bmp", (160, 120))


def test_a_mask_of_the_camera_size_reads_as_before(tmp_path):
    m = np.zeros((120, 160), bool)
    m[30:90, 60:100] = True
    Image.fromarray(m.astype(np.uint8) * 255).save(tmp_path / "C1.png")
    np.testing.assert_array_equal(read_mask(tmp_path / "C1.png", (160, 120)), m)
    np.testing.assert_array_equal(read_mask(tmp_path / "C1.png"), m)
