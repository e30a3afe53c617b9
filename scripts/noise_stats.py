"""Silhouette statistics of real background-subtraction masks vs rendered masks under a noise config.

Why: the silhouette noise model (``datagen.frame.noise``) should make rendered masks look like real ones;
this measures both with the same few numbers, scale-free where it matters (the real masks are
1024 x 768 of a person ~600 px tall, ours 320 x 240 of ~150 px):

- roughness: boundary length / boundary length of the mask smoothed at 2 % of the person's height, - 1
  (0 = as smooth as the smoothed outline; ragged boundaries raise it);
- holes: background components enclosed by the person, per mask (>= 2 px);
- blobs: foreground components apart from the largest, per mask (>= 2 px);
- hole_frac / blob_frac: their area as a fraction of the person's area.

Usage: ``python scripts/noise_stats.py [--real DIR] [--config default] [--frames 8] [--size 320x240]``
prints a table (real masks, rendered without noise, rendered with the config's noise and with candidates).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy import ndimage


def mask_stats(m: np.ndarray) -> dict:
    m = np.asarray(m, dtype=bool)
    lab, n = ndimage.label(m)
    if n == 0:
        return {}
    sizes = ndimage.sum(m, lab, range(1, n + 1))
    main = lab == (1 + int(np.argmax(sizes)))
    rows = np.flatnonzero(main.any(axis=1))
    height = float(rows[-1] - rows[0] + 1)
    blobs = [s for i, s in enumerate(sizes) if i != int(np.argmax(sizes)) and s >= 2]
    filled = ndimage.binary_fill_holes(m)
    hl, hn = ndimage.label(filled & ~m)
    hsizes = ndimage.sum(filled & ~m, hl, range(1, hn + 1)) if hn else np.zeros(0)
    holes = [s for s in hsizes if s >= 2]

    def perimeter(b):
        return float(np.count_nonzero(b & ~ndimage.binary_erosion(b)))

    smooth = ndimage.gaussian_filter(main.astype(float), max(0.02 * height, 0.5)) > 0.5
    area = float(main.sum())
    return {"roughness": perimeter(main) / max(perimeter(smooth), 1.0) - 1.0, "holes": len(holes),
            "blobs": len(blobs), "hole_frac": float(sum(holes)) / area, "blob_frac": float(sum(blobs)) / area,
            "height_px": height}


def summarise(masks) -> dict:
    rows = [s for s in (mask_stats(m) for m in masks) if s]  # empty views (person out of frame) skipped
    return {k: round(float(np.mean([r[k] for r in rows])), 4) for k in rows[0]} | {"n": len(rows)}


def real_masks(folder: Path) -> list[np.ndarray]:
    from PIL import Image

    out = []
    for p in sorted(folder.glob("*.png")):
        with Image.open(p) as im:
            a = np.asarray(im.convert("L"))
        out.append(a > 127)
    return out


def rendered_masks(config_name: str, frames: int, size: tuple[int, int]) -> list[np.ndarray]:
    from datagen.dataset.build import subject_coefficients
    from datagen.dataset.config import load_config
    from datagen.frame.pipeline import SubjectScene
    from datagen.mocap.motions import make_motion
    from models.body.model import find_body_model, load_body_model
    from models.offline.camera_rigs import default_rig

    c = load_config(config_name)
    body = load_body_model(find_body_model())
    cams = default_rig(size[0], size[1], f=560.0 * size[0] / 640.0)
    out = []
    for s, motion in enumerate(("walk", "box", "reach", "jog")):
        scene = SubjectScene(body, subject_coefficients(body, c.seed, s, 1.5), cams, "pyrender")
        m = make_motion(motion, 60, 30.0)
        for f in np.linspace(0, 59, max(frames // 4, 1)).astype(int):
            v = scene.pose(m.rotations[f], m.root_position[f])
            out += scene.renderer.render(v, body.faces, cams)
        scene.close()
    return out


def main(argv=None) -> int:
    from datagen.dataset.config import load_config
    from datagen.frame.noise import NoiseConfig, apply_noise
    from models.offline.paths import shared_root

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real", default=str(shared_root() / "realcapture" / "tsinghua_lkB" / "masks"))
    ap.add_argument("--config", default="default")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--json", help="also write the table here")
    a = ap.parse_args(argv)
    size = tuple(int(x) for x in a.size.split("x"))
    real = real_masks(Path(a.real))
    clean = rendered_masks(a.config, a.frames, size)
    table = {"real (1024x768)": summarise(real)}
    table["rendered, no noise"] = summarise(clean)
    # the real person seen at our rendered scale: pixel staircases and what survives count alike
    zoom = table["rendered, no noise"]["height_px"] / table["real (1024x768)"]["height_px"]
    table[f"real, scaled x{zoom:.2f}"] = summarise([ndimage.zoom(m.astype(np.float32), zoom, order=1) > 0.5
                                                    for m in real])
    cfg = load_config(a.config).noise
    candidates = {f"config {a.config}": cfg,
                  "old default": NoiseConfig(jitter_px=0.7, jitter_scale_px=3.0, holes=0.5, hole_radius_px=(1, 2),
                                             blobs=0.5, blob_radius_px=(1, 3)),
                  "rough": replace(cfg, jitter_px=1.2, jitter_scale_px=1.5),
                  "rough+holes": replace(cfg, jitter_px=1.2, jitter_scale_px=1.5, holes=1.5, blobs=1.5)}
    for name, nc in candidates.items():
        rng = np.random.default_rng(0)
        table[name] = summarise([apply_noise(m, nc, rng) for m in clean])
    keys = ["n", "height_px", "roughness", "holes", "blobs", "hole_frac", "blob_frac"]
    print("| masks | " + " | ".join(keys) + " |")
    print("|---" * (len(keys) + 1) + "|")
    for name, row in table.items():
        print(f"| {name} | " + " | ".join(str(row.get(k)) for k in keys) + " |")
    if a.json:
        Path(a.json).write_text(json.dumps(table, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
