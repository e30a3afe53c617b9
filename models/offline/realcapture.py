"""Real multi-camera captures in: a ``CalibParams``-style calibration + masks -> a ``hullforge-rig/1`` rig.

The format (``../shared/realcapture/README.md``): per camera, blank-line separated, the index, K as 3 rows
of 3 (with a small skew), one line ``k1 k2`` (radial distortion), and the 3 x 4 world -> camera ``[R | t]``
(OpenCV, ``x_cam = R X + t``). The world is camera 0's frame in unknown units, so nothing in the file
says where "up", the floor or a metre is. Our convention (``models.hull.camera``) is metres, Z up, floor at
z = 0, with the capture volume's centre above the origin. Each of those is found from the data and
reported (:func:`import_calibration` returns the report):

- up: the cameras' image-up directions (``-R[1]``) average to the world's up when the cameras are not
  rolled (true of a ring or dome: their downward tilts cancel); if the camera centres lie on a plane
  (a ring), its normal, signed like that mean, is used instead (independent of the tilts). The hull's
  long axis is reported beside it as a check (a standing person's long axis is vertical);
- units: the hull carved in file units is measured along up; of metres, decimetres, centimetres and
  millimetres the unit that makes it closest to an adult's height (1.7 m) wins, and must give 1.0-2.3 m;
- floor: the lowest level of the hull whose cross-section is half the largest near its bottom (the
  feet, or a hem): below the feet hangs a wedge no camera sees, which the lowest voxel would take for floor;
- origin: the point nearest every optical axis (where the cameras look: the capture volume's centre),
  dropped onto the floor; +Y is camera 0's viewing direction made horizontal;
- distortion: the file's ``k1 k2`` are applied if the hull carved with them is larger than without
  (cones that agree intersect in more volume); the choice and both sizes are reported.

Why in ``models``: importing a real rig is runtime input handling (what ``hullforge pose`` needs for a
real capture), and uses only numpy / scipy / Pillow (via ``models.hull.silhouettes``).
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models.errors import HullforgeError
from models.hull.camera import Camera

log = logging.getLogger(__name__)

__all__ = ["CalibrationFormatError", "RawCamera", "read_calib_params", "find_masks", "import_calibration",
           "UNITS", "ADULT_HEIGHT_M"]

#: Candidate file units, metres per unit.
UNITS = {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 0.001}
ADULT_HEIGHT_M = 1.7
HEIGHT_RANGE_M = (1.0, 2.3)
MAX_ABS_VALUE = 1e6             # any number in a calibration file (pixels, file units)
#: The floor is the lowest slice of the hull holding this fraction of the largest slice near its bottom.
FLOOR_AREA_FRACTION = 0.5


class CalibrationFormatError(HullforgeError):
    """The calibration file or mask folder does not match the format; the message names file and field."""


@dataclass(frozen=True)
class RawCamera:
    """One camera as the file gives it (file units): K (3, 3), dist (k1, k2), R (3, 3), t (3,)."""

    index: int
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray


def read_calib_params(path) -> list[RawCamera]:
    """Parse a CalibParams text file; errors name the file, the camera block and the field."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise CalibrationFormatError(f"{path}: cannot read ({exc})") from None
    except UnicodeDecodeError as exc:
        raise CalibrationFormatError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    cams = []
    for b, block in enumerate(re.split(r"\n\s*\n", text.strip())):
        rows = [ln.split() for ln in block.splitlines() if ln.strip()]
        where = f"{path}: camera block {b + 1}"
        if len(rows) != 8:
            raise CalibrationFormatError(f"{where}: expected 8 lines (index, 3 of K, k1 k2, 3 of [R|t]), "
                                         f"got {len(rows)}")
        try:
            index = int(rows[0][0]) if len(rows[0]) == 1 else None
            K = np.array(rows[1:4], dtype=np.float64)
            dist = np.array(rows[4], dtype=np.float64)
            Rt = np.array(rows[5:8], dtype=np.float64)
        except (ValueError, TypeError):
            raise CalibrationFormatError(f"{where}: non-numeric or ragged values") from None
        if index is None:
            raise CalibrationFormatError(f"{where}: first line must be the camera index alone, got {rows[0]}")
        for name, a, shape in (("K", K, (3, 3)), ("distortion", dist, (2,)), ("[R|t]", Rt, (3, 4))):
            if a.shape != shape:
                raise CalibrationFormatError(f"{where} (camera {index}): field {name} has shape {a.shape}, "
                                             f"expected {shape}")
            if not np.isfinite(a).all() or np.abs(a).max() > MAX_ABS_VALUE:
                raise CalibrationFormatError(f"{where} (camera {index}): field {name} must hold finite numbers "
                                             f"with |x| <= {MAX_ABS_VALUE:g}, got {a.ravel().tolist()}")
        R = Rt[:, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            raise CalibrationFormatError(f"{where} (camera {index}): field R is not a rotation")
        U, _, Vt = np.linalg.svd(R)             # re-orthonormalise the printed 6-decimal values
        cams.append(RawCamera(index, K, dist, U @ Vt, Rt[:, 3].copy()))
    if not cams:
        raise CalibrationFormatError(f"{path}: no camera blocks")
    idx = [c.index for c in cams]
    if len(set(idx)) != len(idx):
        raise CalibrationFormatError(f"{path}: camera indices repeat: {idx}")
    return cams


def find_masks(folder, indices) -> dict[int, Path]:
    """Mask PNG per camera index: the file stems' common prefix stripped, the leading digits left are the index.

    ``lkB_0000_segmented.png`` .. ``lkB_00019_segmented.png`` -> 0 .. 19 (the index appended to
    ``lkB_000``); ``cam03.png`` -> 3. The longest prefix giving every file a distinct index that covers
    ``indices`` wins. Errors name the folder and the missing indices.
    """
    folder = Path(folder)
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".png") if folder.is_dir() else []
    if not files:
        raise CalibrationFormatError(f"{folder}: no PNG masks")
    stems = [p.stem for p in files]
    pre = _common_prefix(stems) if len(files) > 1 else re.sub(r"\d+\D*$", "", stems[0])
    best = {}
    for n in range(len(pre), -1, -1):
        found = {}
        for path, stem in zip(files, stems, strict=True):
            m = re.match(r"(\d+)", stem[n:])
            if m:
                found.setdefault(int(m.group(1)), []).append(path)
        if all(len(v) == 1 for v in found.values()) and set(indices) <= set(found):
            best = {i: v[0] for i, v in found.items()}
            break
    missing = sorted(set(indices) - set(best))
    if missing:
        raise CalibrationFormatError(f"{folder}: no mask for camera index(es) {missing} (found {len(files)} PNGs, "
                                     f"names like {files[0].name})")
    extra = sorted(set(best) - set(indices))
    if extra:       # a camera block lost from the file would otherwise vanish from the rig silently
        raise CalibrationFormatError(f"{folder}: mask {best[extra[0]].name} (index {extra[0]}) has no camera block "
                                     f"in the calibration ({len(extra)} such); expected one mask per camera: "
                                     "move masks of uncalibrated cameras elsewhere")
    return {i: best[i] for i in indices}


def _common_prefix(names: list[str]) -> str:
    a, b = min(names), max(names)
    n = 0
    while n < min(len(a), len(b)) and a[n] == b[n]:
        n += 1
    return a[:n]


def _camera(calib, index: int, **kw) -> Camera:
    """A Camera, its checks (focal lengths, distortion ranges...) reported against the calibration file."""
    try:
        return Camera(**kw)
    except ValueError as exc:
        raise CalibrationFormatError(f"{calib}: camera {index}: {exc}") from None


def _cameras(raw: list[RawCamera], names, sizes, distortion: bool, calib) -> list[Camera]:
    return [_camera(calib, c.index, name=n, K=c.K, R=c.R, t=c.t,
                    dist=np.r_[c.dist, 0.0, 0.0, 0.0] if distortion else np.zeros(5), width=w, height=h)
            for c, n, (w, h) in zip(raw, names, sizes, strict=True)]


def focus_point(raw: list[RawCamera]) -> np.ndarray:
    """The point nearest (least squares) every camera's optical axis: where the rig looks."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c in raw:
        C = -c.R.T @ c.t
        f = c.R[2]
        P = np.eye(3) - np.outer(f, f)
        A += P
        b += P @ C
    return np.linalg.lstsq(A, b, rcond=None)[0]


def up_from_cameras(raw: list[RawCamera]) -> tuple[np.ndarray, dict]:
    """World up (unit, file frame) from the cameras, and how it was found (see module docstring)."""
    img_up = np.array([-c.R[1] for c in raw])
    mean_up = img_up.mean(axis=0)
    mean_up /= np.linalg.norm(mean_up)
    info = {"mean_image_up": mean_up.round(6).tolist(),
            "image_up_spread_deg": float(np.degrees(np.arccos(np.clip(img_up @ mean_up, -1, 1))).mean())}
    up, how = mean_up, "mean of the cameras' image-up directions"
    C = np.array([-c.R.T @ c.t for c in raw])
    if len(raw) >= 4:
        _, s, vt = np.linalg.svd(C - C.mean(axis=0))
        info["camera_plane_flatness"] = float(s[2] / max(s[0], 1e-12))
        if s[2] < 0.05 * s[1]:                   # the centres lie on a plane: a ring
            n = vt[2] * np.sign(vt[2] @ mean_up)
            info["camera_plane_normal"] = n.round(6).tolist()
            info["ring_vs_image_up_deg"] = float(np.degrees(np.arccos(np.clip(n @ mean_up, -1, 1))))
            up, how = n, "normal of the plane of the camera centres (a ring), signed like the image-up mean"
    info["method"] = how
    return up, info


def floor_level(heights: np.ndarray, cell: float, window: float) -> float:
    """The floor under a hull, from voxel heights along up (file units).

    Why not the lowest voxel: cameras above the floor cannot see under the feet, so the hull carries a wedge
    below them (a cone ending several centimetres under the soles). Its cross-section shrinks to nothing,
    while the feet's (or a hem's) is about constant at floor level: the floor is the lowest one-cell slice
    holding ``FLOOR_AREA_FRACTION`` of the largest slice within ``window`` of the bottom.
    """
    h0 = float(heights.min()) - 0.5 * cell
    k = np.floor((heights - h0) / cell).astype(np.int64)
    area = np.bincount(k)
    n_win = max(1, int(np.ceil(window / cell)))
    ref = area[:n_win].max()
    first = int(np.flatnonzero(area >= FLOOR_AREA_FRACTION * ref)[0])
    return h0 + first * cell


def _largest_component(ijk: np.ndarray) -> np.ndarray:
    from scipy import ndimage

    lo = ijk.min(axis=0)
    occ = np.zeros(tuple(ijk.max(axis=0) - lo + 1), dtype=bool)
    occ[tuple((ijk - lo).T)] = True
    lab, n = ndimage.label(occ)
    if n <= 1:
        return np.ones(len(ijk), dtype=bool)
    sizes = np.bincount(lab.ravel())[1:]
    keep = lab[tuple((ijk - lo).T)] == (1 + int(np.argmax(sizes)))
    return keep


def _carve_raw(masks, cams, centre, half, target_cells: int = 80):
    """Coarse-to-fine hull in file units: a box of half-size ``half`` around ``centre``, then its hull's box."""
    from models.hull.carve import carve

    lo, hi = centre - half, centre + half
    hull = carve(masks, cams, bounds=(lo, hi), leaf_size=2 * half / target_cells)
    if len(hull) == 0:
        raise CalibrationFormatError("the masks carve an empty hull in the volume the cameras look at: do the masks "
                                     "match the calibration's camera order?")
    pts = hull.centres()
    keep = _largest_component(hull.ijk)
    pad = 2 * hull.size
    lo, hi = pts[keep].min(axis=0) - pad, pts[keep].max(axis=0) + pad
    return lo, hi


def import_calibration(calib, masks_dir, units: str | None = None,
                       distortion: str = "auto") -> tuple[list[Camera], dict]:
    """Cameras in our convention (metres, Z up, floor z = 0) and a report of how the frame was found.

    calib: the CalibParams text file; masks_dir: one PNG per camera (see :func:`find_masks`), also giving
    the image sizes and camera names (the mask stems, so ``hullforge pose --silhouettes masks_dir`` pairs
    them by name); units: ``m``/``dm``/``cm``/``mm`` or None to find them; distortion: ``auto``, ``on``, ``off``.
    """
    from models.hull.carve import carve
    from models.hull.silhouettes import read_mask

    raw = read_calib_params(calib)
    files = find_masks(masks_dir, [c.index for c in raw])
    masks = [read_mask(files[c.index]) for c in raw]
    names = [files[c.index].stem for c in raw]
    sizes = [(m.shape[1], m.shape[0]) for m in masks]
    up, up_info = up_from_cameras(raw)
    p = focus_point(raw)
    C = np.array([-c.R.T @ c.t for c in raw])
    half = 0.6 * float(np.median(np.linalg.norm(C - p, axis=1)))
    if distortion not in ("auto", "on", "off"):
        raise CalibrationFormatError(f"distortion={distortion!r}: expected 'auto', 'on' or 'off'")

    # Coarse box around where the cameras look (file units), then a fine hull inside the person's box.
    tries = {}
    for dist_on in ((True, False) if distortion == "auto" else (distortion == "on",)):
        cams = _cameras(raw, names, sizes, dist_on, calib)
        lo, hi = _carve_raw(masks, cams, p, half)
        tries[dist_on] = (cams, lo, hi)
    lo = np.min([t[1] for t in tries.values()], axis=0)
    hi = np.max([t[2] for t in tries.values()], axis=0)
    height_raw = float((hi - lo) @ np.abs(up))            # rough, for the first leaf size only
    fine = {}
    for dist_on, (cams, _, _) in tries.items():
        leaf = height_raw / 160.0
        hull = carve(masks, cams, bounds=(lo, hi), leaf_size=leaf)
        fine[dist_on] = (cams, hull)
    if distortion == "auto":
        dist_on = len(fine[True][1]) >= len(fine[False][1])
    else:
        dist_on = distortion == "on"
    cams_raw, hull = fine[dist_on]
    keep = _largest_component(hull.ijk)
    pts = hull.centres()[keep]

    # Up check from the hull's long axis, height, units, floor.
    ev, evec = np.linalg.eigh(np.cov((pts - pts.mean(axis=0)).T))
    long_axis = evec[:, -1] * np.sign(evec[:, -1] @ up)
    h = pts @ up
    half_leaf = 0.5 * hull.size
    height_raw = float(h.max() - h.min() + 2 * half_leaf)
    if units is None:
        unit = min(UNITS, key=lambda u: abs(np.log(height_raw * UNITS[u] / ADULT_HEIGHT_M)))
        how_units = f"the unit making the hull closest to {ADULT_HEIGHT_M} m tall"
    else:
        if units not in UNITS:
            raise CalibrationFormatError(f"units={units!r}: expected one of {list(UNITS)}")
        unit, how_units = units, "given"
    s = UNITS[unit]
    height_m = height_raw * s
    if units is None and not HEIGHT_RANGE_M[0] <= height_m <= HEIGHT_RANGE_M[1]:
        raise CalibrationFormatError(f"{calib}: the hull is {height_raw:.3g} file units tall, no unit of {list(UNITS)} "
                                     f"makes that {HEIGHT_RANGE_M[0]}-{HEIGHT_RANGE_M[1]} m; pass the units explicitly")
    lowest = float(h.min() - half_leaf)
    floor = floor_level(h, hull.size, 0.2 / s)
    height_raw = float(h.max() + half_leaf - floor)
    height_m = height_raw * s

    # Frame: Z = up, Y = camera 0's viewing direction made horizontal, X = Y x Z; origin under the focus point.
    z = up / np.linalg.norm(up)
    f0 = raw[0].R[2] - (raw[0].R[2] @ z) * z
    if np.linalg.norm(f0) < 1e-6:
        f0 = np.cross(z, [1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.cross(z, [0.0, 1.0, 0.0])
    y = f0 / np.linalg.norm(f0)
    x = np.cross(y, z)
    M = np.stack([x, y, z])                                # rows: new axes in the file frame
    origin = p + (floor - p @ z) * z
    cams = [_camera(calib, r.index, name=c.name, K=c.K, R=c.R @ M.T, t=s * (c.R @ origin + c.t), dist=c.dist,
                    width=c.width, height=c.height) for r, c in zip(raw, cams_raw, strict=True)]
    to_new = lambda X: s * (np.asarray(X) - origin) @ M.T  # noqa: E731
    pts_m = to_new(pts)
    centres_m = np.array([c.center for c in cams])
    report = {
        "calibration": str(calib), "masks": str(masks_dir), "n_cameras": len(cams),
        "image_sizes": sorted({f"{w}x{hh}" for w, hh in sizes}),
        "up": {**up_info, "up_file_frame": z.round(6).tolist(),
               "hull_long_axis_file_frame": long_axis.round(6).tolist(),
               "hull_axis_vs_up_deg": float(np.degrees(np.arccos(np.clip(long_axis @ z, -1, 1))))},
        "units": {"unit": unit, "metres_per_unit": s, "method": how_units, "hull_height_file_units": height_raw,
                  "hull_height_m": height_m},
        "floor": {"method": "lowest level of the hull's largest part whose cross-section is at least half the "
                            "largest within 0.2 m of its bottom (below it: the wedge no camera sees under the feet)",
                  "file_units_along_up": floor, "hull_below_floor_m": (floor - lowest) * s},
        "distortion": {"applied": bool(dist_on), "mode": distortion,
                       "hull_voxels_with": len(fine[True][1]) if True in fine else None,
                       "hull_voxels_without": len(fine[False][1]) if False in fine else None},
        "origin": {"method": "point nearest every optical axis, dropped onto the floor",
                   "file_frame": origin.round(6).tolist()},
        "person": {"hull_min_m": pts_m.min(axis=0).round(4).tolist(), "hull_max_m": pts_m.max(axis=0).round(4).tolist(),
                   "footprint_centre_m": pts_m[:, :2].mean(axis=0).round(4).tolist(),
                   "hull_voxels": int(len(pts)), "voxel_file_units": hull.size},
        "cameras_m": {"centre_height_min": float(centres_m[:, 2].min()),
                      "centre_height_max": float(centres_m[:, 2].max()),
                      "ring_radius_mean": float(np.linalg.norm(centres_m[:, :2], axis=1).mean())},
    }
    from models.hull.carve import DEFAULT_BOUNDS

    lo_d, hi_d = DEFAULT_BOUNDS
    # (the wedge under the feet lies below z = 0 by design: the bounds' floor cuts it off)
    report["person"]["inside_default_bounds"] = bool(np.all(pts_m.min(axis=0)[:2] >= lo_d[:2] - 1e-9)
                                                     and np.all(pts_m.max(axis=0) <= hi_d + 1e-9))
    log.info("%s: up %s (%s), units %s (hull %.2f m), distortion %s", calib, z.round(3), up_info["method"], unit,
             height_m, "on" if dist_on else "off")
    return cams, report
