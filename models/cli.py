"""Verb ``pose`` for ``hullforge``: silhouettes on disk + a camera rig -> 3D pose JSON (and a picture).

Silhouettes are matched to cameras by name — a PNG whose stem equals the camera name, else one whose
stem contains it (``C1.png``, ``frame0001_C1.png``) — and, when the names do not match, by sorted
file-name order against the rig's camera order. Any non-zero pixel (any channel; alpha if present)
is silhouette.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: Bones of the 17-joint skeleton drawn in pictures (H3.6M indices).
LIMBS = ((0, 1), (1, 2), (2, 3), (0, 4), (4, 5), (5, 6), (0, 7), (7, 8), (8, 9), (9, 10),
         (8, 11), (11, 12), (12, 13), (8, 14), (14, 15), (15, 16))


def register(subparsers) -> None:
    p = subparsers.add_parser("pose", help="3D pose from silhouette PNGs with the trained models",
                              description=__doc__)
    p.add_argument("--silhouettes", required=True, help="folder of PNG silhouettes (non-zero = person)")
    p.add_argument("--cameras", required=True, help="camera rig JSON (models.camera.save_rig format)")
    p.add_argument("--out", required=True, help="result JSON path (written atomically)")
    p.add_argument("--png", action="store_true", help="also write <out>.png: silhouettes, parts, skeleton")
    p.add_argument("--artifacts", default=None, help="artifacts root (default $HULLFORGE_ARTIFACTS or ./artifacts)")
    p.add_argument("--orientation-model", default="orientation_rvm", help="artifact name (default orientation_rvm)")
    p.add_argument("--parts-model", default="parts_rf", help="artifact name (default parts_rf)")
    p.set_defaults(func=_pose)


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


def pose_figure(path: Path, result, masks=None, truth=None, title: str = "") -> Path:
    """PNG: the silhouettes, the hull's sampled voxels coloured by predicted part, the fitted skeleton
    (red; the part centres' joints dashed grey, ground truth green if given), like the paper's Fig. 6."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from models.io_utils import write_bytes_atomic
    from models.parts import palette

    n_sil = len(masks) if masks is not None else 0
    fig = plt.figure(figsize=(2.2 * n_sil + 10, 5))
    gs = fig.add_gridspec(1, n_sil + 2, width_ratios=[1] * n_sil + [2.2, 2.2], wspace=0.02)
    for i in range(n_sil):
        ax = fig.add_subplot(gs[0, i], aspect="equal")
        ax.imshow(masks[i], cmap="gray")
        ax.set_axis_off()
        ax.set_title(f"view {i + 1}", fontsize=8)
    pts = result.hull.centres()[result.sample_index]
    col = palette()[np.argmax(result.probabilities, axis=1)] / 255.0
    for k, (elev, azim, name) in enumerate(((10, -90, "front"), (10, 0, "side"))):
        ax = fig.add_subplot(gs[0, n_sil + k], projection="3d", computed_zorder=False)
        ax.scatter(*pts.T, c=col, s=3, alpha=0.25, depthshade=False, zorder=1)
        for a, b in LIMBS:
            for J, style in ((result.joints_before, dict(color="0.4", ls="--", lw=1)),
                             (truth, dict(color="g", lw=2)), (result.joints, dict(color="r", lw=2))):
                if J is not None:
                    ax.plot(*np.stack([J[a], J[b]]).T, zorder=5, **style)
        c = pts.mean(0)
        r = 0.55 * np.ptp(pts, axis=0).max()
        ax.set_xlim(c[0] - r, c[0] + r)
        ax.set_ylim(c[1] - r, c[1] + r)
        ax.set_zlim(c[2] - r, c[2] + r)
        ax.view_init(elev=elev, azim=azim)
        ax.set_title(f"parts + skeleton ({name})", fontsize=8)
        ax.set_axis_off()
        ax.dist = 6
    if title:
        fig.suptitle(title, fontsize=9)
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return write_bytes_atomic(path, buf.getvalue())


def run_pose(masks, cams, names, out: Path, png=False, artifacts=None, orientation="orientation_rvm",
             parts="parts_rf") -> Path:
    from models.io_utils import write_json_atomic
    from models.pose import PoseEstimator

    est = PoseEstimator.load(orientation=orientation, parts=parts, artifacts_root=artifacts)
    res = est.estimate(masks, cams)
    d = res.to_dict()
    d["inputs"] = {"silhouettes": names, "cameras": [c.name for c in cams]}
    d["models"] = {k: {"name": v.get("name"), "version": v.get("version")} for k, v in est.cards.items()}
    write_json_atomic(out, d)
    if png:
        pose_figure(Path(out).with_suffix(".png"), res, masks)
    return Path(out)


def _pose(args) -> int:
    masks, cams, names = read_silhouettes(Path(args.silhouettes), Path(args.cameras))
    out = run_pose(masks, cams, names, Path(args.out), png=args.png, artifacts=args.artifacts,
                   orientation=args.orientation_model, parts=args.parts_model)
    print(f"wrote {out}")
    return 0
