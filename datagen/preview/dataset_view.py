"""Look at a built dataset: a text summary (``inspect``) and a Fig.-2-like picture of one frame (``show``).

The picture is an orthographic splat of the voxels (front and side views, painter's order, nearer
voxels drawn last and a little brighter), coloured with ``models.body.parts.palette()``, beside the frame's
silhouettes when the dataset stores them. PIL only: no plotting library needed.

Both verify before they read (``models.offline.dataset_format``): ``inspect`` checks every shard against the
manifest and lists each bad one; ``show`` reads its frame from the verified shard, never through the
virtual ``dataset.h5`` (which would show a missing shard as zeros).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from datagen.dataset import manifest as mf
from datagen.dataset.config import world_summary, world_text
from models.body.parts import N_PARTS, PARTS, palette
from models.offline import dataset_format as fmt
from models.offline import shape_context_cache as sc_cache


def _folder(path) -> Path:
    p = Path(path)
    return p.parent if p.suffix == ".h5" else p


def _manifest(folder: Path) -> dict:
    man = mf.read_manifest(folder)
    if man is None:
        raise fmt.DatasetError(f"{folder}: no {mf.MANIFEST}; not a dataset folder")
    return man


def _world(man: dict) -> dict | None:
    """The manifest's ``world``; for a manifest that lacks it, derived from its resolved
    config (the bases are then unknown)."""
    w = man.get("world")
    if (isinstance(w, dict) and isinstance(w.get("values"), dict) and isinstance(w.get("kind"), str)
            and all(isinstance(w.get(k, []), list) for k in ("extends", "from_base"))):
        return w
    return world_summary(man["config"]) if isinstance(man.get("config"), dict) else None


def check_shards(folder, man: dict, verify: str = "full") -> list[str]:
    """One line per bad shard (not built, missing, truncated, changed, unreadable), then per bad
    shape-context cache entry (``check_caches``); empty if all good."""
    problems = []
    for t in man["tasks"]:
        try:
            fmt.verify_shard(folder, t, verify)
        except fmt.ShardError as exc:
            problems.append(str(exc))
    return problems or sc_cache.check_caches(folder, man, verify)


def inspect_dataset(path, verify: str = "full") -> dict:
    """Summary dict (and its ``text`` rendering): frames per split, voxels per frame, labels, bytes.

    Every shard is verified first (``verify``: "full" hashes each, "fast" trusts size + times recorded
    by an earlier full check); ``problems`` lists the bad ones and then nothing else is read.
    """
    folder = _folder(path)
    man = _manifest(folder)
    tasks = man["tasks"]
    problems = check_shards(folder, man, verify)
    if problems:
        text = "\n".join([f"dataset {man['id']}  ({folder}): {len(problems)} of {len(tasks)} shards bad"]
                         + [f"  BAD {p}" for p in problems])
        return {"id": man["id"], "folder": str(folder), "complete": False, "problems": problems, "text": text}
    done = [t for t in tasks if t.get("sha256")]
    with fmt.open_merged(folder, man, verify=None) as f:
        F = int(f["frames/subject"].shape[0])
        off = f["frames/voxel_offset_global"][:]
        per = np.diff(off)
        hist = np.zeros(N_PARTS, dtype=np.int64)
        step = 1 << 22
        n = int(f["voxels/label"].shape[0])
        for a in range(0, n, step):
            hist += np.bincount(f["voxels/label"][a:a + step].astype(np.int64), minlength=N_PARTS)[:N_PARTS]
        S = int(f["samples/index"].shape[1]) if F else 0
        D = (int(f["samples/shape_context"].shape[2]) if "samples/shape_context" in f
             else fmt.descriptor_config(f).sc_dim) if F else 0
        vs = float(f.attrs["voxel_size"]) if "voxel_size" in f.attrs else None
    nbytes = sum(int(t.get("bytes") or 0) for t in done)
    splits = {k: {"subjects": v["subjects"], "sequences": v["sequences"],
                  "frames": sum(t["n_frames"] for t in done if t["split"] == k)} for k, v in man["split"].items()}
    info = {
        "id": man["id"], "folder": str(folder), "complete": bool(man.get("complete")), "problems": [],
        "shards": f"{len(done)}/{len(tasks)}", "frames": F, "voxel_size_m": vs,
        "voxels_per_frame": {"mean": float(per.mean()) if F else 0.0, "min": int(per.min()) if F else 0,
                             "max": int(per.max()) if F else 0},
        "samples_per_frame": S, "shape_context_dim": D, "bytes_per_frame": nbytes / F if F else None,
        "bytes_total": nbytes, "splits": splits,
        "label_fraction": {PARTS[i]: round(float(hist[i] / max(hist.sum(), 1)), 4) for i in range(N_PARTS)},
    }
    info["world"] = _world(man)
    lines = [f"dataset {info['id']}  ({folder})", f"  shards {info['shards']}  complete={info['complete']}  "
             f"frames {F}  {nbytes / 1e6:.1f} MB ({(info['bytes_per_frame'] or 0) / 1e3:.0f} kB/frame)",
             f"  voxels/frame mean {info['voxels_per_frame']['mean']:.0f} "
             f"[{info['voxels_per_frame']['min']}, {info['voxels_per_frame']['max']}] at {vs} m; "
             f"{S} samples x {D} shape-context bins"]
    if info["world"] is not None:
        lines.append("  " + world_text(info["world"]))
    for k, v in splits.items():
        lines.append(f"  {k:5s} {v['frames']:6d} frames  subjects {v['subjects']}  sequences {v['sequences']}")
    lines.append("  labels (fraction of voxels):")
    items = list(info["label_fraction"].items())
    for a in range(0, len(items), 4):
        lines.append("    " + "  ".join(f"{k:>10s} {v:6.3f}" for k, v in items[a:a + 4]))
    info["text"] = "\n".join(lines)
    return info


def splat(centres, labels, axes=(0, 2), depth_axis=1, height: int = 360, extent=None, towards=-1) -> Image.Image:
    """Orthographic picture of voxels (N, 3) metres coloured by part labels (N,).

    axes: world axes drawn as (right, up); depth_axis: the viewing axis; towards=-1 means the viewer is
    on the negative side (front view of a body facing -Y). extent: ((lo_u, hi_u), (lo_v, hi_v)) metres.
    """
    c = np.asarray(centres, dtype=np.float64)
    u, v, d = c[:, axes[0]], c[:, axes[1]], c[:, depth_axis] * -towards
    if extent is None:
        pad = 0.1
        extent = ((u.min() - pad, u.max() + pad), (v.min() - pad, v.max() + pad))
    (u0, u1), (v0, v1) = extent
    scale = height / (v1 - v0)
    width = max(int(np.ceil((u1 - u0) * scale)), 8)
    img = np.full((height, width, 3), 255, dtype=np.uint8)
    order = np.argsort(-d)  # far first
    px = ((u[order] - u0) * scale).astype(int)
    py = ((v1 - v[order]) * scale).astype(int)
    dd = d[order]
    shade = 0.6 + 0.4 * (dd.max() - dd) / max(np.ptp(dd), 1e-9)  # nearer = brighter
    cols = (palette()[np.asarray(labels)[order].astype(int)] * shade[:, None]).astype(np.uint8)
    r = max(int(round(scale * 0.008)), 1)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            yy, xx = py + dy, px + dx
            ok = (yy >= 0) & (yy < height) & (xx >= 0) & (xx < width)
            img[yy[ok], xx[ok]] = cols[ok]
    return Image.fromarray(img)


def show_frame(path, frame: int, out=None, height: int = 360) -> Path:
    """Write a PNG: hull front + side views coloured by part, then the frame's silhouettes."""
    folder = _folder(path)
    man = _manifest(folder)
    done = [t for t in man["tasks"] if t.get("sha256")]
    starts = np.cumsum([0] + [int(t["n_frames"]) for t in done])
    if not 0 <= frame < starts[-1]:
        raise fmt.DatasetError(f"{folder}: frame {frame} out of range [0, {starts[-1]})")
    i = int(np.searchsorted(starts, frame, side="right") - 1)
    with fmt.open_shard(folder, done[i]) as h:  # the frame's own shard, verified
        d = fmt.read_frame(h, frame - int(starts[i]))
        cams = fmt.shard_cameras(h) if "masks" in d else None
    if cams is not None:  # per-task rigs: the masks are padded to the dataset's largest rig
        d["masks"] = [d["masks"][c][: cam.height, : cam.width] for c, cam in enumerate(cams)]
    c, lab = d["centres"], d["label"]
    lo, hi = c.min(axis=0) - 0.1, c.max(axis=0) + 0.1
    front = splat(c, lab, (0, 2), 1, height, ((lo[0], hi[0]), (lo[2], hi[2])), towards=-1)
    side = splat(c, lab, (1, 2), 0, height, ((lo[1], hi[1]), (lo[2], hi[2])), towards=1)
    panels = [front, side]
    if "masks" in d:
        for m in d["masks"]:
            rows, cols = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
            if len(rows):  # crop to the person (+10% margin) so the four views stay readable
                pad = max(2, int(0.1 * (rows[-1] - rows[0])))
                m = m[max(rows[0] - pad, 0):rows[-1] + pad + 1, max(cols[0] - pad, 0):cols[-1] + pad + 1]
            h = height
            w = int(round(m.shape[1] * h / m.shape[0]))
            im = Image.fromarray(np.where(m, 0, 255).astype(np.uint8)).resize((w, h), Image.NEAREST)
            panels.append(im.convert("RGB"))
    gap = 8
    W = sum(p.width for p in panels) + gap * (len(panels) + 1)
    sheet = Image.new("RGB", (W, height + 2 * gap + 18), "white")
    x = gap
    for p in panels:
        sheet.paste(p, (x, gap + 18))
        x += p.width + gap
    seq = d["sequence"].decode() if isinstance(d["sequence"], bytes) else str(d["sequence"])
    ImageDraw.Draw(sheet).text((gap, 3), f"frame {frame}: subject {int(d['subject'])}, {seq} #{int(d['frame'])}, "
                                         f"{len(c)} voxels, parts by colour; silhouettes", fill="black")
    import io

    from models.store.files import write_bytes_atomic

    out = Path(out) if out else folder / f"show_frame{frame}.png"
    buf = io.BytesIO()
    sheet.save(buf, format="PNG")
    write_bytes_atomic(out, buf.getvalue())     # replaces a file (or planted symlink), never writes through it
    return out
