"""BVH (Biovision hierarchy) reader: the skeleton, the channel layout and the raw frame values.

Kept free of any naming scheme or axis convention: values stay in the file's own units and axes
(CMU: Y up, "CMU units" or centimetres). ``datagen.mocap.retarget`` maps a :class:`BvhMotion` onto our rig.

Why a hand-written parser: BVH is a tiny grammar, and at the boundary we want errors that name the
file, the line and what was expected (a truncated download or a hand-edited frame line should say
where it broke, not raise a bare ``ValueError`` from numpy).

Conventions
- A joint's channels are applied in the order listed: position channels give the local translation
  (replacing the OFFSET on the axes they name), rotation channels compose intrinsically as listed,
  ``Zrotation Yrotation Xrotation`` -> R = Rz(z) @ Ry(y) @ Rx(x), angles in degrees.
- World position of joint j: p_j = p_parent + G_parent @ t_j, G_j = G_parent @ R_j.

What is refused (a :class:`BvhError`, never another exception): anything outside the grammar (an
End Site or OFFSET outside a joint, a second CHANNELS or OFFSET in one joint, a repeated channel,
a duplicated joint name), numbers that are not finite or exceed ``MAX_ABS_VALUE``, ``Frames:`` outside
[1, ``MAX_FRAMES``], ``Frame Time:`` outside [``MIN_FRAME_TIME``, ``MAX_FRAME_TIME``] seconds, more
frame lines than declared, and a rest skeleton without height: this project reads human motion, so
the root must stand above the lowest rest joint on the BVH up axis, Y (all OFFSETs zero is the common
case). A UTF-8 byte-order mark is accepted. Lines end at LF, CRLF or CR only (as editors number them);
other Unicode line separators are whitespace. Memory: the frames array and one block of frame lines.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from models.errors import HullforgeError

ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
_AXIS = {"X": 0, "Y": 1, "Z": 2}

#: Limits on what a file may declare (far beyond any capture: they only stop garbage and overflow).
MAX_ABS_VALUE = 1e6        # any OFFSET or channel value, file units or degrees
MAX_FRAMES = 10_000_000    # ~23 h at 120 fps
MAX_JOINTS = 1000
MIN_FRAME_TIME = 1e-4      # seconds (10 kHz)
MAX_FRAME_TIME = 10.0      # seconds
MAX_LINE_CHARS = 1 << 20   # a frame line of MAX_JOINTS x 6 channels is ~100 KB


class BvhError(HullforgeError):
    """A BVH file that cannot be read; the message names the file, the line and what was expected."""

    def __init__(self, path, line: int | None, message: str):
        self.path, self.line = str(path), line
        where = f"{path}:{line}" if line is not None else str(path)
        super().__init__(f"{where}: {message}")


@dataclass
class BvhMotion:
    """One BVH file.

    joints: (J,) names in file order (parent before child). parents: (J,) int, -1 for the root.
    offsets: (J, 3) float64, file units, rest translation from the parent joint.
    channels: per joint, the channel names in file order. channel_index: per joint, the (n_j,) column
    indices of its channels in ``frames``. end_sites: joint index -> (3,) End Site offset, file units.
    frame_time: seconds per frame as the header says. frames: (F, C) float64 raw values (degrees, units).
    n_frames_declared: the header's ``Frames:`` (``frames`` may hold fewer when ``max_frames`` was given).
    """

    path: str
    joints: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    channels: list[tuple[str, ...]]
    channel_index: list[np.ndarray]
    frame_time: float
    frames: np.ndarray
    n_frames_declared: int
    end_sites: dict[int, np.ndarray] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def index(self, name: str) -> int:
        return self.joints.index(name)

    def children(self, j: int) -> list[int]:
        return [int(c) for c in np.flatnonzero(self.parents == j)]

    def local_rotations(self) -> np.ndarray:
        """(F, J, 3, 3) local rotation per joint and frame, the rotation channels composed as listed."""
        F, J = self.n_frames, len(self.joints)
        out = np.broadcast_to(np.eye(3), (F, J, 3, 3)).copy()
        for j, (names, cols) in enumerate(zip(self.channels, self.channel_index, strict=True)):
            R = None
            for name, col in zip(names, cols, strict=True):
                if name not in ROTATION_CHANNELS:
                    continue
                E = _elementary(_AXIS[name[0]], np.radians(self.frames[:, col]))
                R = E if R is None else R @ E
            if R is not None:
                out[:, j] = R
        return out

    def local_translations(self) -> np.ndarray:
        """(F, J, 3) local translation per joint, file units: the OFFSET, or the position channels."""
        out = np.broadcast_to(self.offsets, (self.n_frames, len(self.joints), 3)).copy()
        for j, (names, cols) in enumerate(zip(self.channels, self.channel_index, strict=True)):
            for name, col in zip(names, cols, strict=True):
                if name in POSITION_CHANNELS:
                    out[:, j, _AXIS[name[0]]] = self.frames[:, col]
        return out

    def root_positions(self) -> np.ndarray:
        """(F, 3) root joint position, file units and axes."""
        return self.local_translations()[:, 0]

    def forward_kinematics(self, rest: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Global rotations (F, J, 3, 3) and joint positions (F, J, 3), file units and axes.

        rest=True gives the skeleton of the OFFSETs with identity rotations, (1, J, 3, 3) and (1, J, 3).
        """
        if rest:
            R = np.broadcast_to(np.eye(3), (1, len(self.joints), 3, 3)).copy()
            T = self.offsets[None].copy()
        else:
            R, T = self.local_rotations(), self.local_translations()
        G = np.empty_like(R)
        P = np.empty_like(T)
        for j, p in enumerate(self.parents):
            if p < 0:
                G[:, j], P[:, j] = R[:, j], T[:, j]
            else:
                G[:, j] = G[:, p] @ R[:, j]
                P[:, j] = P[:, p] + np.einsum("fij,fj->fi", G[:, p], T[:, j])
        return G, P


def _elementary(axis: int, angle: np.ndarray) -> np.ndarray:
    """(F, 3, 3) rotation about one coordinate axis by angle (F,) radians."""
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(angle.shape + (3, 3))
    a, b = [(1, 2), (2, 0), (0, 1)][axis]
    R[..., axis, axis] = 1.0
    R[..., a, a], R[..., a, b], R[..., b, a], R[..., b, b] = c, -s, s, c
    return R


class _Lines:
    """Lines of an open text file, read as they are needed, with 1-based line numbers as editors count
    them (ends: LF, CRLF, CR; a form feed, U+2028, U+0085 or \\x1c inside a line is whitespace)."""

    def __init__(self, path: str, fh):
        self.path, self.fh, self.i = path, fh, 0

    def line(self) -> str | None:
        """The next line (None at the end of the file); ``self.i`` is then its number."""
        try:
            s = self.fh.readline(MAX_LINE_CHARS + 1)
        except OSError as e:
            raise BvhError(self.path, self.i + 1, f"cannot read: {e}") from None
        if not s:
            return None
        self.i += 1
        if len(s) > MAX_LINE_CHARS:
            raise BvhError(self.path, self.i, f"line longer than {MAX_LINE_CHARS} characters; expected a BVH "
                           "text line")
        return s

    def next(self, expected: str) -> tuple[list[str], int]:
        while (s := self.line()) is not None:
            toks = s.split()
            if toks:
                return toks, self.i
        raise BvhError(self.path, self.i, f"file ends early (truncated?): expected {expected}")


def _floats(path, line, toks, n, what) -> np.ndarray:
    if len(toks) != n:
        raise BvhError(path, line, f"expected {n} numbers for {what}, found {len(toks)}")
    try:
        v = np.array([float(t) for t in toks])
    except ValueError:
        raise BvhError(path, line, f"expected {n} numbers for {what}, found {' '.join(toks)!r}") from None
    if not np.all(np.isfinite(v)):
        raise BvhError(path, line, f"non-finite value in {what}: {' '.join(toks)}")
    if np.any(np.abs(v) > MAX_ABS_VALUE):
        raise BvhError(path, line, f"value out of range in {what}: {' '.join(toks)} (|x| <= {MAX_ABS_VALUE:g})")
    return v


def _parse_hierarchy(path: str, src: _Lines):
    joints: list[str] = []
    parents: list[int] = []
    offsets: list[np.ndarray] = []
    channels: list[tuple[str, ...]] = []
    end_sites: dict[int, np.ndarray] = {}
    toks, ln = src.next("HIERARCHY")
    if toks[0] != "HIERARCHY":
        raise BvhError(path, ln, f"expected HIERARCHY, found {toks[0]!r}")
    toks, ln = src.next("ROOT")
    if toks[0] != "ROOT" or len(toks) < 2:
        raise BvhError(path, ln, f"expected 'ROOT <name>', found {' '.join(toks)!r}")
    stack: list[int] = []          # joint index per open brace; -2 marks an End Site block
    pending: tuple[str, str] | None = ("joint", " ".join(toks[1:]))
    seen: set[int] = set()         # joints that already have an OFFSET / CHANNELS line: ids * 2 + kind
    n_channels = 0
    while True:
        toks, ln = src.next("'}' or MOTION" if not stack and pending is None else "joint body")
        key = toks[0]
        if pending is not None and key != "{":
            what = f"joint {pending[1]!r}" if pending[0] == "joint" else "End Site"
            raise BvhError(path, ln, f"expected '{{' after {what}, found {' '.join(toks)!r}")
        if key == "{":
            if pending is None:
                raise BvhError(path, ln, "unexpected '{'")
            kind, name = pending
            pending = None
            if kind == "end":
                stack.append(-2)
                continue
            if name in joints:
                raise BvhError(path, ln, f"duplicate joint name {name!r}; joint names must be unique")
            if len(joints) >= MAX_JOINTS:
                raise BvhError(path, ln, f"more than {MAX_JOINTS} joints")
            joints.append(name)
            parents.append(next((s for s in reversed(stack) if s >= 0), -1))
            offsets.append(np.zeros(3))
            channels.append(())
            stack.append(len(joints) - 1)
        elif key == "}":
            if not stack:
                raise BvhError(path, ln, "unbalanced '}'")
            stack.pop()
        elif key == "OFFSET":
            if not stack:
                raise BvhError(path, ln, "OFFSET outside a joint")
            v = _floats(path, ln, toks[1:], 3, "OFFSET")
            if stack[-1] >= 0:
                if 2 * stack[-1] in seen:
                    raise BvhError(path, ln, f"second OFFSET in joint {joints[stack[-1]]!r}")
                seen.add(2 * stack[-1])
            if stack[-1] == -2:
                end_sites[next(s for s in reversed(stack) if s >= 0)] = v
            else:
                offsets[stack[-1]] = v
        elif key == "CHANNELS":
            if not stack or stack[-1] < 0:
                raise BvhError(path, ln, "CHANNELS outside a joint")
            try:
                n = int(toks[1])
            except (IndexError, ValueError):
                raise BvhError(path, ln, "expected 'CHANNELS <n> <names...>'") from None
            names = tuple(toks[2:])
            if 2 * stack[-1] + 1 in seen:
                raise BvhError(path, ln, f"second CHANNELS line in joint {joints[stack[-1]]!r} "
                               "(it would shift every frame column)")
            seen.add(2 * stack[-1] + 1)
            if len(names) != n or n == 0:
                raise BvhError(path, ln, f"CHANNELS says {n} channels but lists {len(names)}")
            bad = [c for c in names if c not in ROTATION_CHANNELS + POSITION_CHANNELS]
            if bad:
                raise BvhError(path, ln, f"unknown channel {bad[0]!r}; expected one of "
                               f"{', '.join(POSITION_CHANNELS + ROTATION_CHANNELS)}")
            if len(set(names)) != len(names):
                raise BvhError(path, ln, f"channel listed twice in joint {joints[stack[-1]]!r}: {' '.join(names)}")
            channels[stack[-1]] = names
            n_channels += n
        elif key == "JOINT":
            if not stack or stack[-1] < 0 or len(toks) < 2:
                raise BvhError(path, ln, "expected 'JOINT <name>' inside a joint (not an End Site)")
            pending = ("joint", " ".join(toks[1:]))
        elif key == "End" and toks[1:2] == ["Site"]:
            if not stack or stack[-1] < 0:
                raise BvhError(path, ln, "End Site outside a joint: expected it inside a joint's braces")
            pending = ("end", "")
        elif key == "MOTION" and not stack:
            break
        else:
            raise BvhError(path, ln, f"unknown token {key!r}; expected ROOT/JOINT/End Site/OFFSET/"
                           "CHANNELS/'{'/'}'" + (" or MOTION" if not stack else ""))
        if not stack and pending is None:
            # root closed: only MOTION may follow (one skeleton per file)
            toks, ln = src.next("MOTION")
            if toks[0] != "MOTION":
                raise BvhError(path, ln, f"expected MOTION after the hierarchy, found {toks[0]!r}")
            break
    if pending is not None or stack:
        raise BvhError(path, ln, "hierarchy not closed before MOTION")
    return joints, parents, offsets, channels, end_sites, n_channels


def _check_rest_height(path, parents, offsets, end_sites) -> None:
    """Refuse a rest skeleton whose root is not above its lowest joint on Y, the BVH up axis: there is
    no body height to scale by (retargeting divides by it), e.g. every OFFSET zero."""
    P = np.zeros((len(parents), 3))
    for j, p in enumerate(parents):
        P[j] = offsets[j] if p < 0 else P[p] + offsets[j]
    pts = np.concatenate([P, np.array([P[j] + e for j, e in end_sites.items()]).reshape(-1, 3)])
    if not np.any(offsets[1:]) and not any(np.any(e) for e in end_sites.values()):
        raise BvhError(path, None, "field 'OFFSET': every joint OFFSET is zero; expected a skeleton with "
                       "bone lengths")
    if not P[0, 1] - pts[:, 1].min() > 1e-9 * max(1.0, float(np.abs(pts).max())):
        raise BvhError(path, None, "field 'OFFSET': the rest skeleton has no height (the root is not above "
                       "its lowest joint on Y, the BVH up axis); expected a standing human skeleton")


def _header_value(path, src: _Lines, label: str) -> tuple[str, int]:
    toks, ln = src.next(label)
    words = label.split()
    if toks[: len(words)] != words or len(toks) != len(words) + 1:
        raise BvhError(path, ln, f"expected '{label} <value>', found {' '.join(toks)!r}")
    return toks[-1], ln


#: Frame lines parsed per block (at most this many, or this much text): one block's text and tokens are
#: in memory at a time, beside the frames array.
_BLOCK_ROWS = 4096
_BLOCK_CHARS = 1 << 22


def load_bvh(path, max_frames: int | None = None) -> BvhMotion:
    """Parse a BVH file; ``max_frames`` reads only the first frames (fast tests, previews).

    Memory: the (F, C) float64 frames and one block of frame lines; the text is read as it is parsed, so
    a file needs about its own size again (at most ~4x, for one-character values)."""
    path = str(path)
    try:
        size = Path(path).stat().st_size
        fh = open(path, encoding="utf-8-sig", errors="replace", newline=None)   # noqa: SIM115 (closed below)
    except OSError as e:
        raise BvhError(path, None, f"cannot read: {e}") from None
    with fh:
        return _load(path, _Lines(path, fh), size, max_frames)


def _load(path: str, src: _Lines, size: int, max_frames: int | None) -> BvhMotion:
    joints, parents, offsets, channels, end_sites, n_ch = _parse_hierarchy(path, src)
    v, ln = _header_value(path, src, "Frames:")
    try:
        n_decl = int(v)
    except ValueError:
        raise BvhError(path, ln, f"expected an integer frame count, found {v!r}") from None
    if not 1 <= n_decl <= MAX_FRAMES:
        raise BvhError(path, ln, f"field 'Frames': expected an integer in [1, {MAX_FRAMES}], found {v!r}")
    v, ln = _header_value(path, src, "Frame Time:")
    try:
        frame_time = float(v)
    except ValueError:
        raise BvhError(path, ln, f"expected a frame time in seconds, found {v!r}") from None
    if not (math.isfinite(frame_time) and MIN_FRAME_TIME <= frame_time <= MAX_FRAME_TIME):
        raise BvhError(path, ln, f"field 'Frame Time': expected seconds in [{MIN_FRAME_TIME:g}, "
                       f"{MAX_FRAME_TIME:g}], found {v!r}")
    want = n_decl if max_frames is None else min(n_decl, int(max_frames))
    # a frame line holds at least 2 * n_ch - 1 characters: never allocate for more rows than the file holds
    frames = np.empty((min(want, size // (2 * n_ch) + 1), n_ch), dtype=np.float64)
    n, first_error, chars = 0, None, 0
    rows: list[str] = []
    row_lines: list[int] = []
    while n + len(rows) < want:
        s = src.line()
        if s is None:
            break
        if s.strip():
            rows.append(s)
            row_lines.append(src.i)
            chars += len(s)
            if len(rows) == _BLOCK_ROWS or chars >= _BLOCK_CHARS:
                if first_error is None:
                    first_error = _parse_block(path, rows, row_lines, n, n_ch, frames)
                n += len(rows)
                rows, row_lines, chars = [], [], 0
    if rows and first_error is None:
        first_error = _parse_block(path, rows, row_lines, n, n_ch, frames)
    n += len(rows)
    if n < want:
        while src.line() is not None:        # the line count of the whole file, for the message
            pass
        raise BvhError(path, src.i, f"truncated: header declares {n_decl} frames, file holds {n} frame lines")
    if max_frames is None:
        while (s := src.line()) is not None:
            if s.strip():
                raise BvhError(path, src.i, f"header declares {n_decl} frames but the file holds more "
                               "frame lines (a wrong 'Frames:' or two files joined?)")
    if first_error is not None:
        raise first_error
    _check_rest_height(path, parents, offsets, end_sites)
    idx, start = [], 0
    for ch in channels:
        idx.append(np.arange(start, start + len(ch)))
        start += len(ch)
    return BvhMotion(path=path, joints=joints, parents=np.array(parents, dtype=np.int64),
                     offsets=np.array(offsets, dtype=np.float64).reshape(-1, 3), channels=channels,
                     channel_index=idx, frame_time=frame_time, frames=frames[:n] if n < len(frames) else frames,
                     n_frames_declared=n_decl, end_sites=end_sites)


def _parse_block(path, rows: list[str], row_lines: list[int], k0: int, n_ch: int, out: np.ndarray):
    """Parse frame lines ``k0 ...`` into ``out``; return the BvhError of the first bad one (or None): the
    error is raised once the file is known not to be truncated, as a whole-file parse would."""
    counts = np.fromiter((len(r.split()) for r in rows), dtype=np.int64, count=len(rows))
    bad = np.flatnonzero(counts != n_ch)
    if bad.size:
        k = int(bad[0])
        return BvhError(path, row_lines[k], f"frame {k0 + k}: expected {n_ch} channel values, found {counts[k]}")
    block = out[k0:k0 + len(rows)]
    try:
        block[:] = np.array(" ".join(rows).split(), dtype=np.float64).reshape(len(rows), n_ch)
    except ValueError:
        for k, r in enumerate(rows):
            try:
                _floats(path, row_lines[k], r.split(), n_ch, f"frame {k0 + k}")
            except BvhError as e:
                return e
        raise
    finite = np.isfinite(block)
    if not finite.all():
        k = int(np.flatnonzero(~finite.all(axis=1))[0])
        return BvhError(path, row_lines[k], f"frame {k0 + k}: non-finite value (NaN/inf); expected finite numbers")
    big = np.abs(block) > MAX_ABS_VALUE
    if big.any():
        k = int(np.flatnonzero(big.any(axis=1))[0])
        return BvhError(path, row_lines[k], f"frame {k0 + k}: value out of range ({block[k][big[k]][0]:g}); "
                        f"expected |x| <= {MAX_ABS_VALUE:g}")
    return None


def load_bvh_dir(directory, max_frames: int | None = None, pattern: str = "*.bvh"):
    """All BVH files under ``directory`` (recursive, sorted). Returns (motions, errors).

    A bad file does not stop the batch: its :class:`BvhError` goes into ``errors`` and the rest load.
    """
    motions: list[BvhMotion] = []
    errors: list[BvhError] = []
    root = Path(directory)
    if not root.is_dir():
        return motions, [BvhError(root, None, "not a directory of BVH files")]
    for p in sorted(root.rglob(pattern)):
        try:
            motions.append(load_bvh(p, max_frames=max_frames))
        except BvhError as e:
            errors.append(e)
    return motions, errors
