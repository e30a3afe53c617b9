"""Contact sheet: one frame's silhouettes beside a shaded render of the posed body, as one PNG.

The quickest check that cameras, posing and masks agree: a pose error shows in the shaded view, a
camera error as a silhouette that does not match it. Usage:

    hullforge render sheet out.png [--bvh ../shared/mocap/cmu/mb_converted_from_amc/13_17.bvh --frame 100]
        [--motion box] [--backend pyrender|blender] [--posing blender|numpy] [--width 320 --height 240]

The subject is the mean body of the latest PCA body model (the MakeHuman base mesh if none is built).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

GAP = 4


def make_sheet(masks, shaded: np.ndarray, labels=None) -> Image.Image:
    """Grid of the masks ((H, W) bool each, two per row) with the shaded image ((h, w, 3) uint8) on the right.

    The shaded image is scaled to the grid's height. White = body, black = background.
    """
    if not masks:
        raise ValueError("make_sheet: no masks")
    labels = list(labels) if labels is not None else [f"view {i}" for i in range(len(masks))]
    H = max(m.shape[0] for m in masks)
    W = max(m.shape[1] for m in masks)
    cols = 2 if len(masks) > 1 else 1
    rows = (len(masks) + cols - 1) // cols
    grid_w, grid_h = cols * W + (cols - 1) * GAP, rows * H + (rows - 1) * GAP
    sh = Image.fromarray(np.asarray(shaded, dtype=np.uint8))
    sh = sh.resize((max(1, round(sh.width * grid_h / sh.height)), grid_h), Image.BILINEAR)
    sheet = Image.new("RGB", (grid_w + GAP + sh.width, grid_h), (60, 60, 60))
    draw = ImageDraw.Draw(sheet)
    for i, (m, lab) in enumerate(zip(masks, labels, strict=True)):
        x, y = (i % cols) * (W + GAP), (i // cols) * (H + GAP)
        sheet.paste(Image.fromarray(np.asarray(m, dtype=np.uint8) * 255).convert("RGB"), (x, y))
        draw.text((x + 3, y + 2), f"{lab}  {int(np.count_nonzero(m))} px", fill=(255, 80, 80))
    sheet.paste(sh, (grid_w + GAP, 0))
    return sheet


def write_sheet(path, vertices, faces, cameras, renderer=None, view_camera=None) -> Path:
    """Render ``cameras`` (masks) and a shaded front view of the mesh; write the sheet atomically.

    vertices (V, 3) metres, faces (F, 3); ``renderer`` any ``datagen.render.Renderer`` (default pyrender);
    ``view_camera`` the shaded view (default: 2.4 m in front of the body, facing it).
    """
    from datagen.render.pyrender_backend import PyrenderRenderer
    from models.hull.camera import look_at

    path = Path(path)
    pr = PyrenderRenderer()
    renderer = renderer or pr
    masks = renderer.render(vertices, faces, cameras)
    if view_camera is None:
        c = np.asarray(vertices).mean(axis=0)
        view_camera = look_at(c + np.array([0.0, -2.4, 0.2]), c, size=(480, 640), name="front")
    shaded = pr.render_shaded(vertices, faces, view_camera)
    sheet = make_sheet(masks, shaded, [c.name for c in cameras])
    import io

    from models.store.files import write_bytes_atomic

    buf = io.BytesIO()
    sheet.save(buf, format="PNG")
    write_bytes_atomic(path, buf.getvalue())
    return path


def _subject():
    """Rest vertices, faces, heads, tails, rolls, skin weights of the mean PCA body, or the base mesh."""
    from models.body.model import find_body_model, load_body_model

    try:
        body = load_body_model(find_body_model())
        heads, tails = body.bones()
        return body.vertices(), body.faces, heads, tails, body.roll, body.weights_idx, body.weights_val
    except FileNotFoundError:
        from datagen.body import assets
        from datagen.body.makehuman import floor_base_body

        b = floor_base_body(assets.mpfb2_dir())
        return b.vertices, b.faces, b.heads, b.tails, b.roll, b.weights_idx, b.weights_val


def _posed_body(bvh: str | None, motion: str | None, frame: int, posing: str):
    """(vertices (V, 3), faces, title): the subject posed at a BVH or built-in motion frame (or at rest)."""
    from models.body import skeleton as sk

    rest, faces, heads, tails, roll, wi, wv = _subject()
    title = "rest pose"
    if bvh is None and motion is None:
        R = np.broadcast_to(np.eye(3), (31, 3, 3))
        root_pos = heads[0]
    else:
        if bvh is not None:
            from datagen.mocap import bvh as bvh_mod
            from datagen.mocap import retarget

            mot = retarget.retarget(bvh_mod.load_bvh(bvh, max_frames=None), heads, tails)
        else:
            from datagen.mocap.motions import make_motion

            mot = make_motion(motion, max(frame + 1, 60), 30.0)
        f = min(frame, mot.n_frames - 1)
        R, root_pos = mot.rotations[f], mot.root_position[f]
        title = f"{mot.name} frame {f}" + (" (synthetic)" if mot.synthetic else "")
    if posing == "blender":
        from datagen.blender.scene import build_body, reset

        reset()
        verts, _ = build_body(rest, faces, heads, tails, roll, wi, wv).pose(np.asarray(R), np.asarray(root_pos))
        reset()
    else:
        verts = sk.skin(rest, heads, wi, wv, R, root_pos)
    return verts, faces, title


def render_sheet(out: str | Path, bvh: str | None = None, motion: str | None = None, frame: int = 0,
                 posing: str = "blender", backend: str = "pyrender", width: int = 320, height: int = 240) -> Path:
    """One frame (a BVH file's or a built-in motion's, or the rest pose) rendered through the default rig."""
    if frame < 0:          # a frame past the end is clamped to the last (the title says which); -1 was not
        raise ValueError(f"--frame {frame}: expected a frame number >= 0")
    for name, v in (("width", width), ("height", height)):
        if not 16 <= v <= 4096:
            raise ValueError(f"--{name} {v}: expected pixels in [16, 4096]")
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    from datagen.render import make_renderer
    from models.offline.camera_rigs import default_rig

    verts, faces, _title = _posed_body(bvh, motion, frame, posing)
    cams = default_rig(width, height, f=560.0 * width / 640.0)
    return write_sheet(out, verts, faces, cams, renderer=make_renderer(backend))
