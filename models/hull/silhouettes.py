"""Silhouette masks from image files, paired with a rig's cameras, and the checks that refuse bad ones.

Runtime input reading (what downstream inference feeds ``PoseEstimator``), so it lives in ``models``;
Pillow is imported inside the reader.

Mask rule (documented threshold): a pixel is silhouette when its value is at least half of full scale
(>= 128 for 8-bit, >= 32768 for 16-bit). The value is the alpha channel when the image has a
transparent pixel; an opaque RGBA / LA image (alpha all at full scale) is judged by its colour
channels, like RGB: the brightest channel of the pixel (so a red-on-black mask works). Palette
images are expanded first. A mask is expected to be black and white: when more than
``MAX_GREY_FRACTION`` of its pixels are grey (between 1/8 and 7/8 of full scale; antialiased edges
are far fewer) it is refused as "not a binary mask" (a photograph or a depth map given by mistake).

PNG files are checked chunk by chunk (signature, lengths, CRC-32, IEND) before decoding, because a
flipped byte in the compressed data can still decode to a plausible wrong image.

Pairing: a mask belongs to a camera by exact, case-sensitive name (``C1.png`` for camera ``C1``), or
through an explicit mapping camera -> file stem / folder name. Never by sorted order: a camera
without its file, or a file no camera claims (when a camera lacks one), is an error naming both.

Layouts (:func:`discover`):
- one frame: ``DIR/<cam>.png`` per camera;
- a sequence, one folder per camera: ``DIR/<cam>/<anything><frame number>.png``;
- a sequence, flat: ``DIR/<cam>_<frame number>.png`` (separator ``_``, ``-`` or ``.``).
"""

from __future__ import annotations

import io
import logging
import os
import re
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from models.errors import HullforgeError
from models.hull.camera import Camera, load_rig

log = logging.getLogger(__name__)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: Silhouette = value >= THRESHOLD * full scale.
THRESHOLD = 0.5
#: A mask with more grey pixels than this fraction is not a binary mask.
MAX_GREY_FRACTION = 0.10
#: A silhouette covering more of its image than this looks inverted (a person rarely fills 60 %).
MAX_COVERAGE = 0.6
#: A hull filling more of the carve volume than this looks inverted.
MAX_HULL_FILL = 0.5
SUFFIXES = (".png",)


class MaskError(HullforgeError):
    """An input mask (or the set of them) that cannot be used; the message names the file or camera."""


# ---------------------------------------------------------------------------------------- one mask
def _check_png(data: bytes, path) -> tuple[bytes, list[bytes]]:
    """Raise MaskError unless every chunk is whole with its CRC and IEND is there; return (IHDR data, IDATs)."""
    if data[:8] != PNG_SIGNATURE:
        raise MaskError(f"{path}: not a PNG file (bad signature)")
    pos, seen_end = 8, False
    ihdr, idat = b"", []
    while pos < len(data):
        if pos + 12 > len(data):
            raise MaskError(f"{path}: corrupt PNG: truncated chunk header at byte {pos}")
        length, ctype = struct.unpack(">I4s", data[pos:pos + 8])
        end = pos + 12 + length
        if end > len(data):
            raise MaskError(f"{path}: corrupt PNG: chunk {ctype!r} at byte {pos} runs past the end (truncated?)")
        (crc,) = struct.unpack(">I", data[end - 4:end])
        if zlib.crc32(data[pos + 4:end - 4]) != crc:
            raise MaskError(f"{path}: corrupt PNG: CRC mismatch in chunk {ctype!r} at byte {pos}")
        pos = end
        if ctype == b"IHDR":
            ihdr = data[pos - length - 4:pos - 4]
        elif ctype == b"IDAT":
            idat.append(data[pos - length - 4:pos - 4])
        elif ctype == b"IEND":
            seen_end = True
            break
    if not seen_end:
        raise MaskError(f"{path}: corrupt PNG: no IEND chunk (truncated?)")
    return ihdr, idat


_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}   # PNG colour type -> samples per pixel
_ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2))


def _check_png_rows(ihdr: bytes, idat: list[bytes]) -> None:
    """Raise MaskError unless the IDAT stream inflates to exactly the rows IHDR promises.

    Pillow decodes a zlib stream that ends early (whole chunks, good CRCs) without complaint, leaving the
    missing rows black: half a silhouette, silently. Run after ``Image.open`` has bounded the pixel count
    (decompression bombs), inflating in bounded pieces."""
    try:
        w, h, depth, ctype, _, _, interlace = struct.unpack(">IIBBBBB", ihdr)
        bits = depth * _CHANNELS[ctype]
    except (struct.error, KeyError):
        return                                    # Pillow has refused or will refuse this header
    passes = _ADAM7 if interlace else ((0, 0, 1, 1),)
    expected = 0
    for x0, y0, dx, dy in passes:
        pw, ph = -(-(w - x0) // dx) if w > x0 else 0, -(-(h - y0) // dy) if h > y0 else 0
        if pw and ph:
            expected += ph * (1 + -(-pw * bits // 8))
    z, total = zlib.decompressobj(), 0
    try:
        for buf in idat:
            while buf and total <= expected:
                total += len(z.decompress(buf, 1 << 20))
                buf = z.unconsumed_tail
        while not z.eof and total <= expected:
            out = z.decompress(b"", 1 << 20)
            if not out:
                break
            total += len(out)
    except zlib.error as e:
        raise MaskError(f"corrupt PNG: image data does not inflate ({e})") from None
    if total != expected or not z.eof:
        raise MaskError(f"corrupt PNG: image data holds {'more than ' if total > expected else ''}"
                        f"{total} bytes, the {w} x {h} header needs {expected} (truncated or damaged)")


def _values(im) -> tuple[np.ndarray, float, str]:
    """(H, W) values, full scale and what they came from."""
    mode = im.mode
    if mode == "P":
        im = im.convert("RGBA")
        mode = "RGBA"
    if mode == "1":
        return np.asarray(im, dtype=np.uint8), 1.0, "bilevel"
    if mode in ("I;16", "I;16B", "I;16L", "I"):
        return np.asarray(im, dtype=np.int64), 65535.0, "16-bit grey"
    if mode not in ("L", "LA", "RGB", "RGBA", "PA"):
        raise MaskError(f"unsupported image mode {mode!r}; expected a black/white L, RGB or RGBA image")
    a = np.asarray(im)
    if a.ndim == 2:
        return a, 255.0, "grey"
    if mode in ("LA", "RGBA", "PA"):
        alpha = a[..., -1]
        if alpha.min() < 255:
            return alpha, 255.0, "alpha"
        a = a[..., :-1]
    return a.max(axis=-1), 255.0, "colour"


#: Pixels an image may declare when no camera size is given (a 8192 x 8192 mask, 256 MB as RGBA).
MAX_PIXELS = 1 << 26


def _check_size(path, size: tuple[int, int], expect: tuple[int, int] | None, who: str) -> None:
    """Refuse from the header, before decoding: a 13000 x 13000 RGBA PNG would decode to 676 MB."""
    w, h = size
    if expect is not None and (w, h) != tuple(expect):
        raise MaskError(f"{path}: image is {w} x {h}, {who} expects {expect[0]} x {expect[1]}")
    if w * h > MAX_PIXELS:
        raise MaskError(f"{path}: image is {w} x {h}, more than {MAX_PIXELS} pixels")


def read_mask(path: str | os.PathLike, expect: tuple[int, int] | None = None,
              who: str = "the camera") -> np.ndarray:
    """(H, W) bool silhouette from an image file; :class:`MaskError` naming the file when it is unusable.
    ``expect``: the (width, height) it must have (the camera's), checked from the header before decoding."""
    from PIL import Image

    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise MaskError(f"{path}: cannot read: {e.strerror or e}") from None
    png = _check_png(data, path) if path.suffix.lower() == ".png" or data[:4] == PNG_SIGNATURE[:4] else None
    if png is not None and len(png[0]) == 13:
        _check_size(path, struct.unpack(">II", png[0][:8]), expect, who)
    try:
        with Image.open(io.BytesIO(data)) as im:
            _check_size(path, im.size, expect, who)       # any format: the size is in its header
            if png is not None and im.format == "PNG":
                _check_png_rows(*png)
            im.load()
            v, full, source = _values(im)
    except MaskError as e:
        raise MaskError(f"{path}: {e}") from None
    except (OSError, SyntaxError, ValueError, EOFError, struct.error, zlib.error, Image.DecompressionBombError) as e:
        raise MaskError(f"{path}: cannot decode image: {e}") from None
    if v.size == 0:
        raise MaskError(f"{path}: empty image")
    grey = np.count_nonzero((v > full / 8) & (v < 7 * full / 8)) / v.size
    if grey > MAX_GREY_FRACTION:
        raise MaskError(f"{path}: not a binary mask: {100 * grey:.1f} % of pixels ({source}) are grey, at most "
                        f"{100 * MAX_GREY_FRACTION:.0f} % allowed; expected black background, white silhouette")
    return v >= THRESHOLD * full


# --------------------------------------------------------------------------- checks before carving
def check_masks(masks, names) -> None:
    """Refuse empty or inverted-looking silhouettes ("silhouettes look inverted or empty")."""
    for m, name in zip(masks, names, strict=True):
        m = np.asarray(m, dtype=bool)
        n = int(np.count_nonzero(m))
        if n == 0:
            raise MaskError(f"{name}: silhouettes look inverted or empty: no silhouette pixel "
                            f"(value >= {THRESHOLD:.0%} of full scale)")
        cover = n / m.size
        if cover > MAX_COVERAGE:
            raise MaskError(f"{name}: silhouettes look inverted or empty: the silhouette covers "
                            f"{100 * cover:.0f} % of the image (at most {100 * MAX_COVERAGE:.0f} %); "
                            "is the mask inverted (person black on white)?")


def check_hull(hull, bounds, leaf_size: float, where: str = "hull") -> None:
    """Refuse a hull that fills most of the carve volume or spans it wall to wall.

    bounds: (lo, hi) of the carve volume (metres); leaf_size its cell. The floor face is not a wall (a
    standing person touches it). A hull touching all four side walls spans the whole capture area,
    which no person does: that is a background silhouette, not a body.
    """
    lo, hi = (np.asarray(b, dtype=np.float64) for b in bounds)
    n = np.maximum(np.ceil((hi - lo) / float(leaf_size) - 1e-9), 1).astype(np.int64)
    total = float(np.prod(n))
    fill = len(hull) / total
    if fill > MAX_HULL_FILL:
        raise MaskError(f"{where}: silhouettes look inverted or empty: the visual hull fills {100 * fill:.0f} % "
                        f"of the carve volume (at most {100 * MAX_HULL_FILL:.0f} %)")
    if len(hull):
        ijk = hull.ijk
        walls = [ijk[:, 0].min() == 0, ijk[:, 0].max() == n[0] - 1, ijk[:, 1].min() == 0, ijk[:, 1].max() == n[1] - 1]
        if all(walls):
            raise MaskError(f"{where}: silhouettes look inverted or empty: the visual hull touches all four "
                            "side walls of the carve volume")


# --------------------------------------------------------------------------------------- pairing
def parse_camera_map(spec) -> dict[str, str]:
    """``"C1=cam_a,C2=cam_b"``, a JSON file path holding ``{"C1": "cam_a"}``, or a dict -> {camera: name}."""
    import json

    if spec is None or spec == "":
        return {}
    if isinstance(spec, dict):
        out = dict(spec)
    elif Path(str(spec)).suffix.lower() == ".json":
        p = Path(spec)
        try:
            out = json.loads(p.read_text())
        except (OSError, ValueError, RecursionError) as e:
            raise MaskError(f"{p}: cannot read the camera map: {e}") from None
        if not isinstance(out, dict):
            raise MaskError(f"{p}: the camera map must be a JSON object camera -> file or folder name")
    else:
        out = {}
        for item in str(spec).split(","):
            cam, sep, name = item.strip().partition("=")
            if not sep or not cam or not name:
                raise MaskError(f"--camera-map: expected CAMERA=NAME[,CAMERA=NAME...], found {item.strip()!r}")
            out[cam.strip()] = name.strip()
    bad = [k for k, v in out.items() if not isinstance(k, str) or not isinstance(v, str) or not v
           or "/" in v or "\\" in v or v in (".", "..")]
    if bad:
        raise MaskError(f"camera map: entry {bad[0]!r} must map a camera name to a plain file stem / folder name")
    names = list(out.values())
    if len(set(names)) != len(names):
        raise MaskError("camera map: two cameras map to the same name")
    return out


def _pairing_error(folder, missing, unclaimed) -> MaskError:
    return MaskError(f"{folder}: cannot pair masks with cameras by name (exact, case-sensitive): no mask for "
                     f"camera(s) {', '.join(missing)}; unmatched file(s)/folder(s): "
                     f"{', '.join(unclaimed) or 'none'}. Rename them or pass --camera-map CAMERA=NAME,...")


_TRAILING = re.compile(r"(\d+)$")


@dataclass
class MaskSequence:
    """Where each frame's masks are: ``files[k][c]`` is frame ``frames[k]``'s mask for ``cameras[c]``.

    layout: "single", "folders" or "flat". frames: frame numbers (0 for a single frame).
    """

    folder: Path
    layout: str
    cameras: list
    frames: list[int]
    files: list[list[Path]]
    ignored: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.frames)

    def names(self, k: int) -> list[str]:
        return [str(f.relative_to(self.folder)) for f in self.files[k]]

    def read(self, k: int) -> list[np.ndarray]:
        """Masks of the k-th frame in camera order, checked (:func:`check_masks`) and sized to the cameras."""
        masks = [read_mask(f, cam.size, f"camera {cam.name!r}")
                 for f, cam in zip(self.files[k], self.cameras, strict=True)]
        for f, m, cam in zip(self.files[k], masks, self.cameras, strict=True):
            if tuple(m.shape[::-1]) != tuple(cam.size):
                raise MaskError(f"{f}: image is {m.shape[1]} x {m.shape[0]}, camera {cam.name!r} expects "
                                f"{cam.size[0]} x {cam.size[1]}")
        check_masks(masks, [str(f) for f in self.files[k]])
        return masks


def parse_frames(spec) -> tuple[int | None, int | None, int]:
    """``START:STOP[:STEP]`` (frame numbers, STOP exclusive, parts optional) -> (start, stop, step)."""
    if spec is None or spec == "":
        return None, None, 1
    parts = str(spec).split(":")
    if len(parts) not in (2, 3):
        raise MaskError(f"--frames: expected START:STOP[:STEP], found {spec!r}")
    try:
        vals = [int(p) if p.strip() else None for p in parts]
    except ValueError:
        raise MaskError(f"--frames: expected integers in START:STOP[:STEP], found {spec!r}") from None
    step = vals[2] if len(vals) == 3 and vals[2] is not None else 1
    if step < 1 or any(v is not None and v < 0 for v in vals[:2]):
        raise MaskError(f"--frames: START and STOP must be >= 0 and STEP >= 1, found {spec!r}")
    return vals[0], vals[1], step


def _numbered(paths, folder, label, pattern=None) -> dict[int, Path]:
    out: dict[int, Path] = {}
    for p in paths:
        m = pattern.fullmatch(p.stem) if pattern is not None else _TRAILING.search(p.stem)
        if m is None:
            raise MaskError(f"{p}: no frame number at the end of the file name (expected e.g. {label}_000123.png)")
        n = int(m.group(1))
        if n in out:
            raise MaskError(f"{folder}: frame {n} of {label} appears twice: {out[n].name} and {p.name}")
        out[n] = p
    return out


def discover(folder, cameras, camera_map=None, frames=None) -> MaskSequence:
    """Find the masks of every camera and frame under ``folder`` (layouts in the module docstring).

    camera_map: {camera name: file stem or folder name} for cameras whose masks are named otherwise.
    frames: ``(start, stop, step)`` over frame numbers (see :func:`parse_frames`). A frame missing for
    some camera is an error naming it.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise MaskError(f"{folder}: not a folder of silhouette masks")
    cmap = parse_camera_map(camera_map)
    unknown = sorted(set(cmap) - {c.name for c in cameras})
    if unknown:
        raise MaskError(f"camera map names camera(s) {', '.join(unknown)} that the rig does not have")
    want = [cmap.get(c.name, c.name) for c in cameras]
    cam_names = [c.name for c in cameras]
    entries = sorted(folder.iterdir())
    images = [p for p in entries if p.is_file() and p.suffix.lower() in SUFFIXES]
    dirs = {p.name: p for p in entries if p.is_dir()}
    start, stop, step = frames if frames is not None else (None, None, 1)

    by_stem = {p.stem: p for p in images}
    if any(w in by_stem for w in want) or (not dirs and not any(_flat_match(p.stem, want) for p in images)):
        missing = [c for c, w in zip(cam_names, want, strict=True) if w not in by_stem]
        if missing or not images:
            claimed = set(want)
            raise _pairing_error(folder, missing or cam_names, [p.name for p in images if p.stem not in claimed])
        ignored = [p.name for p in images if p.stem not in set(want)]
        if ignored:
            log.warning("%s: ignoring %d file(s) no camera claims: %s", folder, len(ignored), ", ".join(ignored))
        seq = MaskSequence(folder, "single", list(cameras), [0], [[by_stem[w] for w in want]], ignored)
        if frames is not None and frames != (None, None, 1) and not _in_range(0, start, stop, step):
            raise MaskError(f"{folder}: one frame (numbered 0) and --frames selects none")
        return seq

    per_cam: list[dict[int, Path]] = []
    if dirs and any(w in dirs for w in want):
        missing = [c for c, w in zip(cam_names, want, strict=True) if w not in dirs]
        if missing:
            raise _pairing_error(folder, missing, [d + "/" for d in dirs if d not in set(want)])
        layout = "folders"
        for c, w in zip(cam_names, want, strict=True):
            files = sorted(p for p in dirs[w].iterdir() if p.is_file() and p.suffix.lower() in SUFFIXES)
            per_cam.append(_numbered(files, dirs[w], c))
        ignored = [d + "/" for d in dirs if d not in set(want)] + [p.name for p in images]
    else:
        layout = "flat"
        groups: dict[str, list[Path]] = {w: [] for w in want}
        unclaimed: list[Path] = []
        for p in images:
            hits = [w for w in want if _flat_match(p.stem, [w])]
            if len(hits) > 1:
                raise MaskError(f"{p}: matches more than one camera ({', '.join(hits)})")
            (groups[hits[0]] if hits else unclaimed).append(p)
        missing = [c for c, w in zip(cam_names, want, strict=True) if not groups[w]]
        if missing:
            raise _pairing_error(folder, missing, [p.name for p in unclaimed] + [d + "/" for d in dirs])
        for c, w in zip(cam_names, want, strict=True):
            pat = re.compile(re.escape(w) + r"[_\-.](\d+)")
            per_cam.append(_numbered(groups[w], folder, c, pat))
        ignored = [p.name for p in unclaimed]
    if ignored:
        log.warning("%s: ignoring %d entr(ies) no camera claims: %s", folder, len(ignored), ", ".join(ignored[:10]))
    numbers = sorted(set().union(*[set(d) for d in per_cam]))
    numbers = [n for n in numbers if _in_range(n, start, stop, step)]
    if not numbers:
        raise MaskError(f"{folder}: no frame in the requested range")
    for c, d in zip(cam_names, per_cam, strict=True):
        lack = [n for n in numbers if n not in d]
        if lack:
            raise MaskError(f"{folder}: camera {c} has no mask for frame(s) "
                            f"{', '.join(map(str, lack[:10]))}{' ...' if len(lack) > 10 else ''}")
    files = [[d[n] for d in per_cam] for n in numbers]
    return MaskSequence(folder, layout, list(cameras), numbers, files, ignored)


def _flat_match(stem: str, names) -> bool:
    return any(re.fullmatch(re.escape(w) + r"[_\-.]\d+", stem) for w in names)


def _in_range(n, start, stop, step) -> bool:
    s = 0 if start is None else start
    return n >= s and (stop is None or n < stop) and (n - s) % step == 0


def read_silhouettes(folder: str | os.PathLike, rig: str | os.PathLike, camera_map: dict[str, str] | None = None
                     ) -> tuple[list[np.ndarray], list[Camera], list[str]]:
    """One frame: (masks, cameras, file names) with masks in camera order; errors name the file."""
    cams = load_rig(rig)
    seq = discover(folder, cams, camera_map)
    if len(seq) != 1:
        raise MaskError(f"{folder}: holds a sequence of {len(seq)} frames; pass a folder --out for a sequence")
    return seq.read(0), cams, seq.names(0)
