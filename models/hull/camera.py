"""Pinhole camera with OpenCV distortion, and the project's rig JSON format.

Conventions (project-wide): world frame Z up, metres. Camera frame is OpenCV's (x right, y down,
z forward); world -> camera is ``x_c = R @ x_w + t``. Pixel ``(u, v)`` = (column, row) with integer
pixel centres, so pixel (0, 0) is centred at u = v = 0 and covers [-0.5, 0.5)^2.

This is the one camera model of the project: datagen renders with it and the runtime carves with it,
so a convention fixed here is fixed everywhere.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from models.errors import RigError
from models.store.files import DuplicateKeyError, unique_keys, write_json_atomic

RIG_FORMAT = "hullforge-rig/1"

#: Limits a camera must satisfy (documented in the README; far beyond any real camera, they stop garbage
#: that would otherwise give a plausible-looking but meaningless hull).
FOCAL_RANGE_PX = (1e-3, 1e6)        # fx, fy
MAX_ABS_PRINCIPAL_PX = 1e6          # |cx|, |cy|, |skew| (before the image size is known)
PRINCIPAL_MARGIN = 1.0              # cx in [-m W, (1 + m) W], cy likewise: within the image +- its size
MAX_SKEW_RATIO = 0.5                # |skew| <= 0.5 fx: image axes within ~27 degrees of perpendicular
MAX_IMAGE_SIDE_PX = 16384           # width, height
MAX_ABS_TRANSLATION_M = 1e6         # |t|
MAX_ABS_RADIAL = 100.0              # |k1|, |k2|, |k3| (OpenCV 5-parameter model)
MAX_ABS_TANGENTIAL = 1.0            # |p1|, |p2|
ROTATION_ATOL = 1e-5                # |R R^T - I| and |det R - 1|
MAX_NAME_LEN = 128
MAX_CAMERAS = 1000
MAX_RIG_BYTES = 64 << 20
CAMERA_FIELDS = ("name", "K", "R", "t", "dist", "width", "height")


def _as_array(value, shape: tuple[int, ...], name: str, cam: str) -> np.ndarray:
    try:
        raw = np.asarray(value)
        if raw.dtype.kind not in "iuf":     # strings ("1.0"), booleans, ints too large for float64
            raise TypeError(f"expected numbers, got {raw.dtype.name} values")
        arr = np.array(raw, dtype=np.float64)
    except (TypeError, ValueError, OverflowError, RecursionError) as exc:
        raise RigError(f"Camera {cam!r}: field {name!r} is not numeric: {str(exc).splitlines()[0]}") from None
    if arr.shape != shape:
        if arr.size == int(np.prod(shape)):
            arr = arr.reshape(shape)
        else:
            raise RigError(f"Camera {cam!r}: field {name!r} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise RigError(f"Camera {cam!r}: field {name!r} contains NaN or inf")
    arr.setflags(write=False)
    return arr


def _check_name(name) -> None:
    """A camera name may name a mask file: one path component, printable, not '.' or '..'."""
    if not isinstance(name, str) or not name:
        raise RigError(f"Camera: field 'name' must be a non-empty string, got {repr(name)[:60]}")
    if (len(name) > MAX_NAME_LEN or name in (".", "..") or any(c in name for c in "/\\")
            or not name.isprintable()):
        raise RigError(f"Camera {name[:40]!r}: field 'name' must be a printable file-name-safe string "
                       f"(no '/', '\\', not '.' or '..', <= {MAX_NAME_LEN} characters)")


@dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated view.

    K: (3, 3) float64 intrinsics in pixels (fx, fy > 0, K[2] = [0, 0, 1]).
    R: (3, 3) float64 world -> camera rotation (orthonormal, det +1).
    t: (3,) float64 world -> camera translation, metres.
    dist: (5,) float64 OpenCV distortion k1, k2, p1, p2, k3 (zeros = pinhole).
    width, height: image size in pixels; masks for this camera are (height, width).
    """

    name: str
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    width: int = 640
    height: int = 480

    def __post_init__(self):
        _check_name(self.name)
        n = self.name
        K = _as_array(self.K, (3, 3), "K", n)
        R = _as_array(self.R, (3, 3), "R", n)
        t = _as_array(self.t, (3,), "t", n)
        dist = _as_array(self.dist, (5,), "dist", n)
        lo, hi = FOCAL_RANGE_PX
        if not (lo <= K[0, 0] <= hi and lo <= K[1, 1] <= hi):
            raise RigError(f"Camera {n!r}: field 'K' needs focal lengths fx, fy in [{lo:g}, {hi:g}] px, "
                           f"got fx={K[0, 0]:g}, fy={K[1, 1]:g}")
        if not np.allclose(K[2], [0.0, 0.0, 1.0]) or abs(K[1, 0]) > 1e-12:
            raise RigError(f"Camera {n!r}: field 'K' last row must be [0, 0, 1] and K[1,0] = 0, "
                           f"got {K.tolist()}")
        if np.abs(K[:2, 1:]).max() > MAX_ABS_PRINCIPAL_PX:
            raise RigError(f"Camera {n!r}: field 'K' principal point and skew must be within "
                           f"+-{MAX_ABS_PRINCIPAL_PX:g} px, got cx={K[0, 2]:g}, cy={K[1, 2]:g}, "
                           f"skew={K[0, 1]:g}")
        if (np.abs(R @ R.T - np.eye(3)).max() > ROTATION_ATOL
                or abs(np.linalg.det(R) - 1.0) > ROTATION_ATOL):
            raise RigError(f"Camera {n!r}: field 'R' must be a rotation (orthonormal, det +1, "
                           f"tolerance {ROTATION_ATOL:g}), got det {np.linalg.det(R):.6g}")
        if np.abs(t).max() > MAX_ABS_TRANSLATION_M:
            raise RigError(f"Camera {n!r}: field 't' must be within +-{MAX_ABS_TRANSLATION_M:g} m, "
                           f"got {t.tolist()}")
        if np.abs(dist[[0, 1, 4]]).max() > MAX_ABS_RADIAL or np.abs(dist[2:4]).max() > MAX_ABS_TANGENTIAL:
            raise RigError(f"Camera {n!r}: field 'dist' (k1, k2, p1, p2, k3) needs |k| <= {MAX_ABS_RADIAL:g} "
                           f"and |p| <= {MAX_ABS_TANGENTIAL:g}, got {dist.tolist()}")
        for fname in ("width", "height"):
            v = getattr(self, fname)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 < v <= MAX_IMAGE_SIDE_PX:
                raise RigError(f"Camera {n!r}: field {fname!r} must be an integer in [1, {MAX_IMAGE_SIDE_PX}] "
                               f"pixels, got {v!r}")
            object.__setattr__(self, fname, int(v))
        m = PRINCIPAL_MARGIN
        if not (-m * self.width <= K[0, 2] <= (1 + m) * self.width
                and -m * self.height <= K[1, 2] <= (1 + m) * self.height):
            raise RigError(f"Camera {n!r}: field 'K' principal point ({K[0, 2]:g}, {K[1, 2]:g}) must lie within "
                           f"the {self.width} x {self.height} image extended by its size on each side "
                           f"([{-m * self.width:g}, {(1 + m) * self.width:g}] x [{-m * self.height:g}, "
                           f"{(1 + m) * self.height:g}] px)")
        if abs(K[0, 1]) > MAX_SKEW_RATIO * K[0, 0]:
            raise RigError(f"Camera {n!r}: field 'K' skew K[0,1] = {K[0, 1]:g} must be within "
                           f"+-{MAX_SKEW_RATIO:g} fx (+-{MAX_SKEW_RATIO * K[0, 0]:g} px)")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "dist", dist)

    # ---------------------------------------------------------------- geometry
    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates, metres: C = -R^T t."""
        return -self.R.T @ self.t

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.width, self.height

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world points, metres -> (N, 3) camera-frame points, metres."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return pts @ self.R.T + self.t

    def project(self, points: np.ndarray, return_depth: bool = False):
        """Project (N, 3) world points (metres) to (N, 2) pixels (u = column, v = row), with distortion.

        Points at or behind the camera plane (z <= 0) get NaN pixels; ``return_depth`` also returns
        the (N,) camera-frame depth z so callers can tell them apart.
        """
        pc = self.to_camera(points)
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # z <= 0 -> NaN below
            x = pc[:, 0] / z
            y = pc[:, 1] / z
            u, v = self.normalized_to_pixels(x, y)
        uv = np.stack([u, v], axis=1)
        uv[z <= 0] = np.nan
        return (uv, z) if return_depth else uv

    def normalized_to_pixels(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised image coordinates (x/z, y/z), any shape -> pixels (u, v): distortion, then K."""
        if np.any(self.dist):
            k1, k2, p1, p2, k3 = self.dist
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
            yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
            x, y = xd, yd
        K = self.K
        return K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]

    # ---------------------------------------------------------------- serialisation
    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "K": self.K.tolist(),
            "R": self.R.tolist(),
            "t": self.t.tolist(),
            "dist": self.dist.tolist(),
            "width": self.width,
            "height": self.height,
        }

    @classmethod
    def from_dict(cls, d: dict) -> Camera:
        if not isinstance(d, dict):
            raise RigError(f"camera entry must be an object, got {type(d).__name__}")
        missing = [k for k in ("name", "K", "R", "t", "width", "height") if k not in d]
        if missing:
            raise RigError(f"camera {d.get('name', '?')!r}: missing field(s) {missing}")
        unknown = sorted(set(d) - set(CAMERA_FIELDS))
        if unknown:   # a typo ("dsit") would silently mean "no distortion"
            raise RigError(f"camera {d.get('name', '?')!r}: unknown field {unknown[0]!r}; expected "
                           f"{', '.join(CAMERA_FIELDS)}")
        return cls(
            name=d["name"],
            K=d["K"],
            R=d["R"],
            t=d["t"],
            dist=d.get("dist", [0.0] * 5),
            width=d["width"],
            height=d["height"],
        )

    def __repr__(self) -> str:
        c = np.round(self.center, 3).tolist()
        return f"Camera({self.name!r}, {self.width}x{self.height}, f={self.K[0, 0]:.1f}, centre={c})"


def intrinsics(f: float, width: int, height: int, fy: float | None = None) -> np.ndarray:
    """(3, 3) K with the principal point at the image centre ((W-1)/2, (H-1)/2 in pixel-centre terms)."""
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f if fy is None else fy, (height - 1) / 2.0],
                     [0.0, 0.0, 1.0]])


def look_at(eye, target, up=(0.0, 0.0, 1.0), K=None, size=(640, 480), name="cam", dist=None) -> Camera:
    """Camera at ``eye`` (3,) metres looking at ``target`` (3,), image 'up' towards world ``up``.

    ``K`` defaults to a 60-degree horizontal field of view centred on the image; ``size`` = (W, H).
    """
    eye = np.asarray(eye, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    up = np.asarray(up, dtype=np.float64)
    z = target - eye
    if np.linalg.norm(z) < 1e-12:
        raise RigError(f"look_at {name!r}: eye and target coincide ({eye})")
    z /= np.linalg.norm(z)
    x = np.cross(z, up)  # OpenCV: y is down, so x = forward x up points right
    if np.linalg.norm(x) < 1e-9:
        raise RigError(f"look_at {name!r}: 'up' {up} is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    t = -R @ eye
    W, H = int(size[0]), int(size[1])
    if K is None:
        K = intrinsics(W / (2.0 * np.tan(np.radians(30.0))), W, H)
    return Camera(name=name, K=K, R=R, t=t, dist=np.zeros(5) if dist is None else dist, width=W, height=H)


# -------------------------------------------------------------------- rig files
def save_rig(path, cameras: list[Camera]) -> Path:
    """Write ``cameras`` as hullforge-rig/1 JSON, atomically (temp file in the same folder + os.replace)."""
    path = Path(path)
    names = [c.name for c in cameras]
    if len(set(names)) != len(names):
        raise RigError(f"save_rig {path}: camera names must be unique, got {names}")
    doc = {"format": RIG_FORMAT, "cameras": [c.to_dict() for c in cameras]}
    write_json_atomic(path, doc, indent=1)
    return path



def load_rig(path: str | os.PathLike) -> list[Camera]:
    """Read a hullforge-rig/1 JSON file; errors (:class:`RigError`) name the file, the camera and the field.

    Mixed image sizes in one rig are fine (Human3.6M mixes 1000 x 1000 and 1000 x 1002).
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise RigError(f"rig file {path}: not found") from None
    except OSError as exc:
        raise RigError(f"rig file {path}: cannot read ({exc.strerror or exc})") from None
    if len(data) > MAX_RIG_BYTES:
        raise RigError(f"rig file {path}: {len(data)} bytes; expected at most {MAX_RIG_BYTES}")
    try:
        doc = json.loads(data.decode("utf-8-sig"), object_pairs_hook=unique_keys)
    except DuplicateKeyError as exc:
        raise RigError(f"rig file {path}: field {exc.args[0]!r} appears twice in one object; expected it once "
                       "(JSON keeps only the last silently)") from None
    except UnicodeDecodeError:
        raise RigError(f"rig file {path}: not UTF-8 text") from None
    except ValueError as exc:     # JSONDecodeError, or a number too long to convert (Python's digit limit)
        raise RigError(f"rig file {path}: not valid JSON ({exc})") from None
    except RecursionError:
        raise RigError(f"rig file {path}: JSON nested too deeply") from None
    if not isinstance(doc, dict) or doc.get("format") != RIG_FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise RigError(f"rig file {path}: field 'format' must be {RIG_FORMAT!r}, got {str(got)[:60]!r}")
    unknown = sorted(set(doc) - {"format", "cameras"})
    if unknown:
        raise RigError(f"rig file {path}: unknown top-level field {unknown[0][:60]!r}; expected format, cameras")
    cams = doc.get("cameras")
    if not isinstance(cams, list) or not cams:
        raise RigError(f"rig file {path}: field 'cameras' must be a non-empty list")
    if len(cams) > MAX_CAMERAS:
        raise RigError(f"rig file {path}: field 'cameras' holds {len(cams)} cameras; expected at most {MAX_CAMERAS}")
    out = []
    for i, entry in enumerate(cams):
        try:
            out.append(Camera.from_dict(entry))
        except ValueError as exc:
            raise RigError(f"rig file {path}: cameras[{i}]: {exc}") from None
    names = [c.name for c in out]
    dup = sorted({x for x in names if names.count(x) > 1})
    if dup:
        raise RigError(f"rig file {path}: camera names must be unique, {dup[0]!r} appears twice")
    return out
