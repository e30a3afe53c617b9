"""Camera rigs per (subject, sequence): the base rig, jittered, or a ring of 3-8 cameras; all seeded.

Why: models trained on one fixed rig learn that rig's hull (its carving artefacts, its voxel-per-pixel
ratio); a real capture has other cameras. Each varied rig is drawn from ``task_rng(seed, "rig:...")`` so
the same config and seed give the same cameras on any machine. Every varied camera keeps the whole
capture volume (:func:`capture_box`) inside its image: its focal length is lowered where needed
(:func:`fit_focal`), otherwise a body near the edge of the volume would be cut off and carved away.
"""

from __future__ import annotations

import json

import numpy as np

from models.hull.camera import Camera, intrinsics, look_at

#: Height (m) the capture volume must be visible up to, and the horizontal margin (m) around the area
#: the root is wrapped into (a body's reach from its hips).
VOLUME_TOP_M = 2.1
VOLUME_MARGIN_M = 0.6
#: Pixels kept free at the image border when fitting the focal length.
BORDER_PX = 2.0


def base_rig(config) -> list[Camera]:
    """The config's rig: "default" at camera.width x height (f scaled with width) or a real rig as loaded
    (``models.offline.camera_rigs.load_any``; its cameras may differ in size)."""
    c = config.camera
    if c.rig == "default":
        from models.offline.camera_rigs import default_rig

        return default_rig(c.width, c.height, f=560.0 * c.width / 640.0)
    from models.offline.camera_rigs import load_any

    return load_any(c.rig)


def capture_box(config, wrap_m: float) -> np.ndarray:
    """(8, 3) corners of the volume every varied camera must see: the root's wrap area plus a body's
    reach, floor to ``VOLUME_TOP_M``, clipped to the carve bounds."""
    lo, hi = (np.asarray(b, dtype=np.float64) for b in config.carve.bounds)
    r = wrap_m + VOLUME_MARGIN_M
    blo = np.maximum([-r, -r, 0.0], lo)
    bhi = np.minimum([r, r, VOLUME_TOP_M], hi)
    return np.array([[x, y, z] for x in (blo[0], bhi[0]) for y in (blo[1], bhi[1]) for z in (blo[2], bhi[2])])


def fit_focal(cam: Camera, corners: np.ndarray, border_px: float = BORDER_PX) -> Camera:
    """``cam`` with fx, fy scaled down (never up) so every corner projects inside the image (pinhole,
    principal point kept). A corner behind the camera is an error: the rig cannot see the volume."""
    pc = corners @ cam.R.T + cam.t
    if np.any(pc[:, 2] <= 0.05):
        raise ValueError(f"camera {cam.name} at {np.round(cam.center, 2).tolist()}: part of the capture volume "
                         "is behind it; use a larger camera.ring_radius_m or smaller jitter")
    x, y = pc[:, 0] / pc[:, 2], pc[:, 1] / pc[:, 2]
    K = cam.K
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    W, H = cam.width, cam.height

    def limit(n, c, size, f):
        room = np.where(n > 0, (size - 1 - border_px - c), (c - border_px))
        with np.errstate(divide="ignore"):
            need = np.where(np.abs(n) > 1e-12, room / np.abs(n), np.inf)
        return min(1.0, float(need.min()) / f)

    s = min(limit(x, cx, W, fx), limit(y, cy, H, fy))
    if s >= 1.0:
        return cam
    K2 = K.copy()
    K2[0, 0] *= s
    K2[1, 1] *= s
    K2[0, 1] *= s
    return Camera(name=cam.name, K=K2, R=cam.R, t=cam.t, dist=cam.dist, width=W, height=H)


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def _size(c, rng: np.random.Generator) -> tuple[int, int]:
    if not c.sizes:
        return int(c.width), int(c.height)
    return tuple(int(v) for v in c.sizes[int(rng.integers(len(c.sizes)))])


def jitter_rig(config, base: list[Camera], rng: np.random.Generator, corners: np.ndarray) -> list[Camera]:
    """The base rig with each camera moved, re-aimed and its focal length scaled (camera.jitter_*)."""
    c = config.camera
    if c.rig == "default" and c.sizes:  # the default rig at another image size
        from models.offline.camera_rigs import default_rig

        w, h = _size(c, rng)
        base = default_rig(w, h, f=560.0 * w / 640.0)
    out = []
    for cam in base:
        d = rng.uniform(-1.0, 1.0, size=3) * [c.jitter_position_m, c.jitter_position_m, c.jitter_height_m]
        centre = cam.center + d
        z = cam.R[2]
        perp = np.cross(z, rng.standard_normal(3))
        Q = _rotation(perp, np.radians(rng.uniform(0.0, c.jitter_aim_deg))) if np.linalg.norm(perp) > 1e-9 \
            else np.eye(3)
        R = cam.R @ Q.T  # the camera's axes turned by Q in the world
        K = cam.K.copy()
        s = 1.0 + rng.uniform(-c.jitter_focal, c.jitter_focal)
        K[0, 0] *= s
        K[1, 1] *= s
        cam2 = Camera(name=cam.name, K=K, R=R, t=-R @ centre, dist=cam.dist, width=cam.width, height=cam.height)
        out.append(fit_focal(cam2, corners))
    return out


def ring_rig(config, rng: np.random.Generator, corners: np.ndarray) -> list[Camera]:
    """n cameras (camera.ring_cameras) spread round a ring of one radius, each at its own height, aimed
    near the volume's centre; one image size (camera.sizes) for the rig."""
    c = config.camera
    n = int(rng.integers(c.ring_cameras[0], c.ring_cameras[1] + 1))
    radius = rng.uniform(*c.ring_radius_m)
    w, h = _size(c, rng)
    a0 = rng.uniform(0.0, 2 * np.pi)
    cams = []
    for i in range(n):
        a = a0 + 2 * np.pi * (i + rng.uniform(-0.25, 0.25)) / n
        eye = np.array([radius * np.cos(a), radius * np.sin(a), rng.uniform(*c.ring_height_m)])
        target = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(0.8, 1.2)])
        f = 2.0 * w  # deliberately long: fit_focal brings it down to what covers the volume
        cam = look_at(eye, target, K=intrinsics(f, w, h), size=(w, h), name=f"R{i + 1}")
        cam = fit_focal(cam, corners)
        if c.jitter_focal:  # wider than the tightest fit by up to jitter_focal (never narrower)
            K = cam.K.copy()
            s = 1.0 - rng.uniform(0.0, c.jitter_focal)
            K[0, 0] *= s
            K[1, 1] *= s
            cam = Camera(name=cam.name, K=K, R=cam.R, t=cam.t, dist=cam.dist, width=w, height=h)
        cams.append(cam)
    return cams


def task_rig(config, base: list[Camera], rng: np.random.Generator, wrap_m: float) -> list[Camera]:
    """The rig of one (subject, sequence): the base rig if nothing varies, else a ring rig (with
    probability camera.ring_probability) or the jittered base rig."""
    c = config.camera
    if not c.varied:
        return list(base)
    corners = capture_box(config, wrap_m)
    if rng.uniform() < c.ring_probability:
        return ring_rig(config, rng, corners)
    return jitter_rig(config, base, rng, corners)


def mask_canvas(config, base: list[Camera]) -> tuple[int, int, int] | None:
    """(cameras, height, width) every shard's stored silhouettes are padded to, so ``dataset.h5`` can view
    them as one array; None when every task has the base rig of one image size (no padding)."""
    c = config.camera
    sizes = {cam.size for cam in base}
    n = len(base)
    if c.varied:
        if c.sizes:
            sizes |= set(c.sizes)
        if c.ring_probability:
            n = max(n, c.ring_cameras[1])
            sizes.add((c.width, c.height))
    elif len(sizes) == 1:
        return None
    return n, max(h for _, h in sizes), max(w for w, _ in sizes)


def pad_masks(masks: list, canvas: tuple[int, int, int]) -> list:
    """Masks (H_c, W_c) bool padded with False to the canvas (cameras, height, width); missing cameras
    are empty masks. A shard's ``cameras`` attribute says which rows/columns are real."""
    n, H, W = canvas
    out = []
    for m in masks:
        p = np.zeros((H, W), dtype=bool)
        p[: m.shape[0], : m.shape[1]] = m
        out.append(p)
    out += [np.zeros((H, W), dtype=bool) for _ in range(n - len(masks))]
    return out


def rig_json(cameras: list[Camera]) -> str:
    """The rig as canonical hullforge-rig/1 JSON text (a shard's ``cameras`` attribute)."""
    from models.hull.camera import RIG_FORMAT

    return json.dumps({"format": RIG_FORMAT, "cameras": [c.to_dict() for c in cameras]}, sort_keys=True,
                      separators=(",", ":"))
