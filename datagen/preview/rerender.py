"""Close the loop on a posed sequence: render the exported BVH with the subject's shape through the same
cameras and compare with the input silhouettes (IoU per view and frame), plus a contact sheet.

A quality figure for captures without ground truth: what is rendered is what was exported (the BVH,
read back with ``datagen.mocap.bvh``), skinned onto the estimated subject (the body model's shape
coefficients the estimator fitted) with the numpy LBS ``models.body.skeleton.skin``, rendered by a backend
of the registry (pyrender by default: no Blender needed). An IoU well below the dataset's usual
values points at a wrong pose, a wrong shape, or masks and cameras that do not agree.
"""

from __future__ import annotations

import io
import logging
from pathlib import Path

import numpy as np

from datagen.mocap.bvh import load_bvh
from models.body.skeleton import BONES, skin
from models.errors import HullforgeError
from models.pose.bvh_export import M_BVH

log = logging.getLogger(__name__)

#: Contact sheet colours: input and render agree (white), input only (red), render only (cyan).
BOTH, INPUT_ONLY, RENDER_ONLY = (255, 255, 255), (230, 60, 60), (60, 200, 230)


def motion_from_bvh(path, scale: float = 1.0):
    """(rest heads (31, 3), rotations (F, 31, 3, 3), root (F, 3)) in our axes and metres, from a BVH written
    by ``models.pose.bvh_export`` (joints named like ``models.body.skeleton.BONES``)."""
    bvh = load_bvh(path)
    missing = [b for b in BONES if b not in bvh.joints]
    if missing:
        raise HullforgeError(f"{path}: not a 31-bone rig BVH: no joint(s) {', '.join(missing[:5])}")
    order = [bvh.index(b) for b in BONES]
    _, rest = bvh.forward_kinematics(rest=True)
    heads = rest[0, order] @ M_BVH.T / scale
    R = np.einsum("ij,fnjk,lk->fnil", M_BVH, bvh.local_rotations()[:, order], M_BVH)
    root = bvh.root_positions() @ M_BVH.T / scale
    return heads, R, root


def iou(a, b) -> float:
    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else 1.0


def overlay(inp, ren) -> np.ndarray:
    """(H, W, 3) uint8: white where both, red input only, cyan render only, black neither."""
    inp, ren = np.asarray(inp, dtype=bool), np.asarray(ren, dtype=bool)
    img = np.zeros(inp.shape + (3,), dtype=np.uint8)
    img[inp & ren] = BOTH
    img[inp & ~ren] = INPUT_ONLY
    img[~inp & ren] = RENDER_ONLY
    return img


def _crop_box(pairs, pad: float = 0.15):
    """(r0, r1, c0, c1): the box around every mask of one view (all frames shown), padded, whole image if
    empty; so a small person fills the tile."""
    union = np.any([np.asarray(a, bool) | np.asarray(b, bool) for a, b in pairs], axis=0)
    H, W = union.shape
    rr, cc = np.flatnonzero(union.any(1)), np.flatnonzero(union.any(0))
    if not rr.size:
        return 0, H, 0, W
    p = int(pad * max(rr[-1] - rr[0], cc[-1] - cc[0])) + 2
    return max(0, rr[0] - p), min(H, rr[-1] + 1 + p), max(0, cc[0] - p), min(W, cc[-1] + 1 + p)


def contact_sheet(rows, labels, view_names, height: int = 160, max_views: int = 8) -> bytes:
    """PNG bytes: one row per frame, one overlay per view (the first ``max_views``, cropped to the person),
    with IoU labels.

    rows: per frame a list of (input mask, rendered mask); labels: per frame a title.
    """
    from PIL import Image, ImageDraw

    gap = 3
    n_views = min(max_views, len(view_names))
    boxes = [_crop_box([p[c] for p in rows]) for c in range(n_views)]
    tiles = []
    for pairs in rows:
        line = []
        for (inp, ren), (r0, r1, c0, c1) in zip(pairs[:n_views], boxes, strict=True):
            im = Image.fromarray(overlay(inp, ren)[r0:r1, c0:c1])
            w = max(1, round(im.width * height / im.height))
            line.append((im.resize((w, height), Image.NEAREST), iou(inp, ren)))
        tiles.append(line)
    W = max(sum(t.width for t, _ in line) + gap * (len(line) - 1) for line in tiles) + 70
    H = len(tiles) * (height + gap) + 16
    sheet = Image.new("RGB", (W, H), (50, 50, 50))
    draw = ImageDraw.Draw(sheet)
    for c, name in enumerate(view_names[:n_views]):
        x = 70 + sum(t.width + gap for t, _ in tiles[0][:c])
        draw.text((x + 2, 2), name, fill=(220, 220, 220))
    for r, (line, lab) in enumerate(zip(tiles, labels, strict=True)):
        y = 16 + r * (height + gap)
        draw.text((3, y + height // 2 - 6), lab, fill=(220, 220, 220))
        x = 70
        for t, v in line:
            sheet.paste(t, (x, y))
            draw.text((x + 3, y + 2), f"IoU {v:.2f}", fill=(255, 200, 0))
            x += t.width + gap
    buf = io.BytesIO()
    sheet.save(buf, format="PNG")
    return buf.getvalue()


def rerender_report(out, seq, body, renderer="pyrender", coeffs=None, bvh_name: str = "motion.bvh",
                    sheet_frames: int = 4, progress: bool = True) -> dict:
    """Render ``out/<bvh_name>`` through ``seq``'s cameras, compare with its masks; write ``rerender.json``
    and ``rerender.png`` (contact sheet of ``sheet_frames`` frames) into ``out``; return the report.

    seq: the ``models.hull.silhouettes.MaskSequence`` that was posed; body: the ``BodyModel`` of the
    estimator; coeffs: the subject's shape (default: ``subject_coeffs`` of ``out/pose.npz``).
    """
    from tqdm.auto import tqdm

    from datagen.render import make_renderer
    from models.store.files import write_bytes_atomic, write_json_atomic

    out = Path(out)
    if coeffs is None:
        with np.load(out / "pose.npz", allow_pickle=False) as z:
            coeffs = z["subject_coeffs"]
            frames = z["frames"].tolist()
        coeffs = coeffs if coeffs.size else None
    else:
        frames = list(seq.frames)
    heads, R, root = motion_from_bvh(out / bvh_name)
    if len(R) != len(seq) or frames != list(seq.frames):
        raise HullforgeError(f"{out / bvh_name}: {len(R)} frames, the input sequence has {len(seq)}")
    body_heads, _ = body.bones(coeffs)
    dev = float(np.abs(body_heads - heads).max())
    if dev > 1e-3:
        log.warning("%s: rest skeleton differs from the body model's by %.4f m; rendering on the BVH's", bvh_name, dev)
    rest = body.vertices(coeffs)
    rend = make_renderer(renderer) if isinstance(renderer, str) else renderer
    cams = seq.cameras
    pick = sorted(set(np.linspace(0, len(seq) - 1, min(sheet_frames, len(seq))).round().astype(int).tolist()))
    per_frame, rows = [], []
    for k in tqdm(range(len(seq)), desc="re-render", unit="frame", disable=None if progress else True):
        verts = skin(rest, heads, body.weights_idx, body.weights_val, R[k], root[k])
        ren = rend.render(verts, body.faces, cams)
        inp = seq.read(k)
        per_frame.append([iou(a, b) for a, b in zip(inp, ren, strict=True)])
        if k in pick:
            rows.append(list(zip(inp, ren, strict=True)))
    M = np.array(per_frame)                                     # (F, views)
    report = {
        "bvh": bvh_name, "renderer": renderer if isinstance(renderer, str) else type(renderer).__name__,
        "frames": [int(f) for f in seq.frames], "cameras": [c.name for c in cams],
        "iou": np.round(M, 4).tolist(), "iou_mean": round(float(M.mean()), 4),
        "iou_per_view": {c.name: round(float(v), 4) for c, v in zip(cams, M.mean(0), strict=True)},
        "iou_per_frame": [round(float(v), 4) for v in M.mean(1)],
        "rest_skeleton_deviation_m": round(dev, 6),
        "sheet": {"file": "rerender.png", "frames": [int(seq.frames[k]) for k in pick],
                  "colours": "white both, red input only, cyan render only"},
    }
    write_json_atomic(out / "rerender.json", report)
    write_bytes_atomic(out / "rerender.png", contact_sheet(rows, [f"frame {seq.frames[k]}" for k in pick],
                                                           [c.name for c in cams]))
    return report
