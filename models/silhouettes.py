"""Silhouette masks from image files, paired with a rig's cameras.

Runtime input reading (what downstream inference feeds ``PoseEstimator``), so it lives in ``models``;
Pillow is imported inside the reader. A PNG is matched to a camera by name: a file whose stem equals the
camera name, else the one file whose stem contains it (``C1.png``, ``frame0001_C1.png``); when the names
do not match, by sorted file-name order against the rig's camera order. Any non-zero pixel (any channel;
alpha if present) is silhouette.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def read_mask(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        a = np.asarray(im)
        if im.mode in ("RGBA", "LA"):
            return a[..., -1] > 127
    return a.any(axis=-1) if a.ndim == 3 else a > 0


def read_silhouettes(folder: Path, rig: Path):
    """(masks, cameras, file names) with masks in camera order; errors name the file and what was expected."""
    from models.camera import load_rig

    cams = load_rig(rig)
    files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() == ".png") if Path(folder).is_dir() else []
    if len(files) < len(cams):
        raise FileNotFoundError(f"{folder}: expected {len(cams)} PNG silhouettes (one per camera of {rig}), "
                                f"found {len(files)}")
    chosen = []
    for cam in cams:
        exact = [f for f in files if f.stem == cam.name]
        part = [f for f in files if cam.name in f.stem]
        chosen.append(exact[0] if exact else part[0] if len(part) == 1 else None)
    if any(c is None for c in chosen) or len(set(chosen)) != len(cams):
        chosen = files[: len(cams)]          # by order
    masks = [read_mask(f) for f in chosen]
    for f, m, cam in zip(chosen, masks, cams, strict=True):
        if tuple(m.shape[::-1]) != tuple(cam.size):
            raise ValueError(f"{f}: image is {m.shape[1]} x {m.shape[0]}, camera {cam.name!r} expects "
                             f"{cam.size[0]} x {cam.size[1]}")
    return masks, cams, [f.name for f in chosen]
