"""Camera rigs: the built-in default, loaders for real calibrations, and one resolver (`load_any`).

Real calibrations live in ``../shared/cameras/`` (see its README for sources and licences); every
loader converts to our :class:`~models.hull.camera.Camera` (OpenCV axes, world -> camera, metres).
The default rig is built in code so a fresh clone needs no external file.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import numpy as np

from models.errors import RigError
from models.hull.camera import MAX_RIG_BYTES, Camera, intrinsics, load_rig, look_at
from models.offline.paths import shared_root

__all__ = [
    "default_rig",
    "load_any",
    "load_campus",
    "load_h36m",
    "load_humaneva",
    "load_shelf",
    "shared_cameras_dir",
    "HUMANEVA_ASSUMED_F",
]

#: Focal length (pixels) assumed for HumanEva-I colour cameras: their intrinsics are not in the shared
#: file (only 640x480 is known). ~765 px gives a ~45 degree horizontal field of view, which frames
#: a standing person over the capture area from the cameras' ~4 m distance.
HUMANEVA_ASSUMED_F = 765.0

#: Image sizes that the VoxelPose calibration files do not carry (Shelf 1032x776, Campus 360x288).
_SHELF_SIZE = (1032, 776)
_CAMPUS_SIZE = (360, 288)


def shared_cameras_dir() -> Path:
    """The real calibrations under the shared data folder (``models.offline.paths.shared_root``)."""
    return shared_root() / "cameras"


def _read_json(path: Path) -> dict:
    try:
        data = Path(path).read_bytes()
        if len(data) > MAX_RIG_BYTES:
            raise RigError(f"calibration file {path}: {len(data)} bytes; expected at most {MAX_RIG_BYTES}")
        return json.loads(data.decode("utf-8-sig"))
    except FileNotFoundError:
        raise RigError(f"calibration file {path}: not found") from None
    except OSError as exc:
        raise RigError(f"calibration file {path}: cannot read ({exc.strerror or exc})") from None
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise RigError(f"calibration file {path}: not valid JSON ({str(exc).splitlines()[0]})") from None


def _field(d: dict, key: str, path: Path, where: str):
    if not isinstance(d, dict) or key not in d:
        raise RigError(f"calibration file {path}: {where}: missing field {key!r}")
    return d[key]


def _unique(path: Path, cams: list[Camera]) -> list[Camera]:
    names = [c.name for c in cams]
    dup = sorted({x for x in names if names.count(x) > 1})
    if dup:
        raise RigError(f"calibration file {path}: camera names must be unique, {dup[0]!r} appears twice")
    return cams


@contextlib.contextmanager
def _malformed(path: Path, where: str = "top level"):
    """Turn a wrong type or shape met while walking a calibration file into one RigError naming it."""
    try:
        yield
    except RigError:
        raise
    except (KeyError, IndexError, TypeError, ValueError, OverflowError, AttributeError, ZeroDivisionError) as exc:
        what = f"missing field {exc}" if isinstance(exc, KeyError) else str(exc).splitlines()[0] if str(exc) \
            else type(exc).__name__
        raise RigError(f"calibration file {path}: {where}: malformed ({what})") from None


# ------------------------------------------------------------------ default
def default_rig(width: int = 640, height: int = 480, f: float = 560.0, radius: float = 4.0,
                height_m: float = 2.0, target=(0.0, 0.0, 1.0)) -> list[Camera]:
    """4 cameras in the HumanEva-I spatial layout: on a ring around the ~3 x 3 m capture area, ~2 m up.

    HumanEva-I's cameras stand ~4 m from the area centre at roughly 90-degree spacing (C1 at +X, C2 at
    -Y, C3 at +Y in the shared calibration); we put four at azimuths 0, 90, 180, 270 degrees (+X, +Y,
    -X, -Y), all looking at ``target`` (metres). f = 560 px at 640 x 480 (~59 degrees horizontal) keeps
    a 2 m person standing anywhere in the area inside every image.
    """
    cams = []
    target = np.asarray(target, dtype=np.float64)
    for i, az in enumerate((0.0, 90.0, 180.0, 270.0)):
        a = np.radians(az)
        eye = np.array([radius * np.cos(a), radius * np.sin(a), height_m])
        cams.append(look_at(eye, target, (0.0, 0.0, 1.0), K=intrinsics(f, width, height),
                            size=(width, height), name=f"C{i + 1}"))
    return cams


# ------------------------------------------------------------------ VideoPose3D (H36M, HumanEva)
def _videopose_camera(ext: dict, K: np.ndarray, dist: np.ndarray, size, name: str, path: Path,
                      where: str) -> Camera:
    """Camera from a VideoPose3D-style extrinsic entry.

    The file's ``R_world_to_cam`` / ``t_world_to_cam_m`` are used; we re-derive t from the mm camera
    centre and the quaternion as a consistency check, so a corrupted file fails loudly.
    """
    R = np.asarray(_field(ext, "R_world_to_cam", path, where), dtype=np.float64)
    t = np.asarray(_field(ext, "t_world_to_cam_m", path, where), dtype=np.float64)
    C = np.asarray(_field(ext, "camera_center_world_mm", path, where), dtype=np.float64) / 1000.0
    q = np.asarray(_field(ext, "orientation_quat_wxyz_cam_to_world", path, where), dtype=np.float64)
    w, x, y, z = q / np.linalg.norm(q)
    R_c2w = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    if not np.allclose(R_c2w.T, R, atol=1e-4) or not np.allclose(-R @ C, t, atol=1e-3):
        raise RigError(f"calibration file {path}: {where}: R_world_to_cam / t_world_to_cam_m disagree "
                         "with the quaternion and camera centre")
    try:
        return Camera(name=name, K=K, R=R, t=t, dist=dist, width=int(size[0]), height=int(size[1]))
    except ValueError as exc:
        raise RigError(f"calibration file {path}: {where}: {exc}") from None


def _videopose_subject(path: Path, subject: str) -> tuple[dict, list]:
    """VideoPose3D camera files: intrinsics by camera id, and the subject's non-empty extrinsics."""
    doc = _read_json(path)
    intr = {c["id"]: c for c in _field(doc, "intrinsics", path, "top level")}
    per_subject = _field(doc, "extrinsics_per_subject", path, "top level")
    exts = [e for e in per_subject.get(subject, []) if e]
    if not exts:
        have = [s for s, v in per_subject.items() if any(v)]
        raise RigError(f"calibration file {path}: no extrinsics for subject {subject!r}; have {have}")
    return intr, exts


def load_h36m(subject: str = "S1", path=None) -> list[Camera]:
    """The 4 Human3.6M cameras for ``subject`` (S1, S5-S9, S11), world Z up, metres.

    Distortion maps to OpenCV order (k1, k2, p1, p2, k3) = (k[0], k[1], p[0], p[1], k[2]). VideoPose3D's
    ``project_to_2d`` uses a simplified tangential term (no factor 2); with |p| ~ 1e-3 the two differ by
    well under a pixel, and we keep the standard model everywhere.
    """
    path = Path(path) if path else shared_cameras_dir() / "h36m_4cam_videopose3d.json"
    with _malformed(path):
        return _unique(path, _load_h36m(path, subject))


def _load_h36m(path: Path, subject: str) -> list[Camera]:
    intr, exts = _videopose_subject(path, subject)
    cams = []
    for i, ext in enumerate(exts):
        where = f"extrinsics_per_subject[{subject}][{i}]"
        cid = _field(ext, "camera_id", path, where)
        if cid not in intr:
            raise RigError(f"calibration file {path}: {where}: camera_id {cid!r} has no intrinsics")
        ci = intr[cid]
        (fx, fy), (cx, cy) = ci["focal_length"], ci["center"]
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        k, p = ci["radial_distortion"], ci["tangential_distortion"]
        dist = np.array([k[0], k[1], p[0], p[1], k[2]])
        cams.append(_videopose_camera(ext, K, dist, (ci["res_w"], ci["res_h"]), cid, path, where))
    return cams


def load_humaneva(subject: str = "S1", path=None, f: float = HUMANEVA_ASSUMED_F) -> list[Camera]:
    """HumanEva-I colour cameras C1-C3: real extrinsics, ASSUMED intrinsics (f px, centred, no distortion).

    The shared file has no intrinsics (see its README); pass ``f`` if you know better.
    """
    path = Path(path) if path else shared_cameras_dir() / "humaneva_I_C1C3_extrinsics_videopose3d.json"
    with _malformed(path):
        return _unique(path, _load_humaneva(path, subject, f))


def _load_humaneva(path: Path, subject: str, f: float) -> list[Camera]:
    intr, exts = _videopose_subject(path, subject)
    cams = []
    for i, ext in enumerate(exts):
        where = f"extrinsics_per_subject[{subject}][{i}]"
        cid = _field(ext, "camera_id", path, where)
        ci = intr.get(cid, {"res_w": 640, "res_h": 480})
        W, H = ci["res_w"], ci["res_h"]
        cams.append(_videopose_camera(ext, intrinsics(f, W, H), np.zeros(5), (W, H), cid, path, where))
    return cams


# ------------------------------------------------------------------ VoxelPose (Shelf, Campus)
def _load_voxelpose(path: Path, size, prefix: str) -> list[Camera]:
    """VoxelPose calibration: x_cam = R (X - T), T = camera centre in mm; fx, fy, cx, cy, k (3), p (2).

    VoxelPose's ``project_point_radial`` is the OpenCV model with p in OpenCV order, so
    dist = (k[0], k[1], p[0], p[1], k[2]); t = -R T / 1000 (metres).
    """
    doc = _read_json(path)
    if not isinstance(doc, dict) or not doc:
        raise RigError(f"calibration file {path}: expected an object of cameras keyed by index")
    with _malformed(path):
        return _unique(path, _voxelpose_cameras(doc, path, size, prefix))


def _voxelpose_cameras(doc: dict, path: Path, size, prefix: str) -> list[Camera]:
    cams = []
    for key in sorted(doc, key=lambda s: int(s) if str(s).isdigit() else str(s)):
        c = doc[key]
        where = f"camera {key!r}"
        R = np.asarray(_field(c, "R", path, where), dtype=np.float64)
        T = np.asarray(_field(c, "T", path, where), dtype=np.float64).reshape(3) / 1000.0
        fx, fy, cx, cy = (float(_field(c, k, path, where)) for k in ("fx", "fy", "cx", "cy"))
        k = np.asarray(c.get("k", [0, 0, 0]), dtype=np.float64).ravel()
        p = np.asarray(c.get("p", [0, 0]), dtype=np.float64).ravel()
        if k.size != 3 or p.size != 2:
            raise RigError(f"calibration file {path}: {where}: field 'k' needs 3 and 'p' 2 values")
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        try:
            cams.append(Camera(name=f"{prefix}{key}", K=K, R=R, t=-R @ T,
                               dist=np.array([k[0], k[1], p[0], p[1], k[2]]), width=size[0], height=size[1]))
        except ValueError as exc:
            raise RigError(f"calibration file {path}: {where}: {exc}") from None
    return cams


def load_shelf(path=None) -> list[Camera]:
    """The 5 Shelf cameras (Belagiannis et al.), 1032 x 776, metres."""
    path = Path(path) if path else shared_cameras_dir() / "shelf_5cam_voxelpose_calibration_shelf.json"
    return _load_voxelpose(path, _SHELF_SIZE, "shelf")


def load_campus(path=None) -> list[Camera]:
    """The 3 Campus cameras (Belagiannis et al.), 360 x 288, metres."""
    path = Path(path) if path else shared_cameras_dir() / "campus_3cam_voxelpose_calibration_campus.json"
    return _load_voxelpose(path, _CAMPUS_SIZE, "campus")


_NAMED = {
    "default": default_rig,
    "humaneva": load_humaneva,
    "h36m": load_h36m,
    "shelf": load_shelf,
    "campus": load_campus,
}


def load_any(path_or_name) -> list[Camera]:
    """Resolve a rig: "default", "humaneva", "h36m", "shelf", "campus" (optionally "h36m:S5",
    "humaneva:S2" for a subject), or the path of a hullforge-rig/1 JSON file."""
    spec = str(path_or_name)
    name, _, arg = spec.partition(":")
    if name.lower() in _NAMED and not Path(spec).exists():
        fn = _NAMED[name.lower()]
        if arg:
            if name.lower() not in ("h36m", "humaneva"):
                raise RigError(f"rig {spec!r}: only h36m and humaneva take a ':subject' suffix")
            return fn(subject=arg)
        return fn()
    p = Path(spec)
    if not p.exists():
        raise RigError(f"rig {spec!r}: not a known rig name ({sorted(_NAMED)}) nor an existing file")
    return load_rig(p)
