"""Measures without ground truth of a pose against the masks it came from: joints strictly inside every
silhouette. In ``models`` because every pose output carries them (``hullforge pose``'s frame JSON,
``models.pose.sequence``'s frames); ``training.plausibility`` reports them over a capture."""

from __future__ import annotations

import numpy as np

from models.body.skeleton import H36M_NAMES

__all__ = ["MASK_RULE", "joints_inside_masks", "mask_outside_mm", "mask_containment"]

#: The containment rule, as the reports state it.
MASK_RULE = ("strict: the joint projects in front of every camera, inside its image, onto a silhouette pixel "
             "(the pixel nearest the projection, no slack); outside: the largest over views of the distance "
             "from the projection to the nearest silhouette pixel, in mm at the joint's depth")


def joints_inside_masks(joints: np.ndarray, masks, cams) -> np.ndarray:
    """(J, C) bool: the joint projects in front of camera c, inside its image, onto a silhouette pixel (the
    pixel nearest the projection)."""
    return mask_outside_mm(joints, masks, cams) == 0


def mask_outside_mm(joints: np.ndarray, masks, cams) -> np.ndarray:
    """(J, C) distance (mm) from joint j's projection in camera c to the nearest silhouette pixel, scaled by
    the joint's depth over the focal length (so a figure in mm, comparable across views); 0 when it lands
    on one, inf behind the camera or for an empty mask. A projection off the image counts its distance to
    the image edge as well."""
    from models.fit.refine import signed_distance

    J = np.asarray(joints, dtype=np.float64).reshape(-1, 3)
    out = np.zeros((len(J), len(cams)))
    for c, (cam, m) in enumerate(zip(cams, masks, strict=True)):
        m = np.asarray(m, dtype=bool)
        uv, z = cam.project(J, return_depth=True)
        front = (z > 0) & np.all(np.isfinite(uv), axis=1)
        u = np.rint(np.where(front, uv[:, 0], 0)).astype(np.int64)
        v = np.rint(np.where(front, uv[:, 1], 0)).astype(np.int64)
        uc, vc = np.clip(u, 0, cam.width - 1), np.clip(v, 0, cam.height - 1)
        on = front & (u == uc) & (v == vc) & m[vc, uc]
        out[~front, c] = np.inf
        miss = front & ~on
        if not miss.any():
            continue
        if not m.any():
            out[miss, c] = np.inf
            continue
        outside = np.maximum(-signed_distance(m), 0.0)         # scipy's distance_transform_edt(~m), exactly
        px = outside[vc[miss], uc[miss]] + np.hypot(u[miss] - uc[miss], v[miss] - vc[miss])
        out[miss, c] = 1000.0 * px * z[miss] / (0.5 * (cam.K[0, 0] + cam.K[1, 1]))
    return out


def mask_containment(joints: np.ndarray, masks, cams, names=None) -> dict:
    """JSON-ready: the fraction of joints strictly inside every mask (:data:`MASK_RULE`), and for each joint
    that is not, how far outside (mm, its worst view) and the views it is outside of."""
    names = list(H36M_NAMES) if names is None else list(names)
    d = mask_outside_mm(joints, masks, cams)
    out = {}
    for j in np.flatnonzero((d > 0).any(axis=1)):
        worst = float(d[j].max())
        out[names[j]] = {"distance_mm": _mm(worst),
                         "views": [cams[c].name for c in np.flatnonzero(d[j] > 0)]}
    return {"rule": MASK_RULE, "joints_inside_every_mask": round(float((d == 0).all(axis=1).mean()), 4),
            "outside": out}


def _mm(v) -> float | None:
    """JSON-ready millimetres: one decimal, None for an infinite distance (behind a camera)."""
    return round(float(v), 1) if np.isfinite(v) else None
