"""Pictures of pose results (the paper's Fig. 6 layout), kept out of the runtime package ``models``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: Bones of the 17-joint skeleton drawn in pictures (H3.6M indices).
LIMBS = ((0, 1), (1, 2), (2, 3), (0, 4), (4, 5), (5, 6), (0, 7), (7, 8), (8, 9), (9, 10),
         (8, 11), (11, 12), (12, 13), (8, 14), (14, 15), (15, 16))


def pose_figure(path: Path, result, masks=None, truth=None, title: str = "") -> Path:
    """PNG: the silhouettes, the hull's sampled voxels coloured by predicted part, the fitted skeleton
    (red; the part centres' joints dashed grey, ground truth green if given), like the paper's Fig. 6."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from models.body.parts import palette
    from models.store.files import write_bytes_atomic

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


# ---------------------------------------------------------------- evaluation (training.pose_eval)
def part_recall_figure(path: Path, recalls: dict, title: str = "") -> Path:
    """PNG: per-part recall as grouped horizontal bars, one colour per scoring variant.

    recalls: ``{variant: {part name: recall in [0, 1] or None}}`` (None = part absent, drawn as no bar).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from models.body.parts import PARTS
    from training.evaluate import save_figure_atomic

    names = list(recalls)
    n = max(len(names), 1)
    fig, ax = plt.subplots(figsize=(7, 0.28 * len(PARTS) * max(1.0, n / 2) + 1))
    h = 0.8 / n
    y = np.arange(len(PARTS))
    for i, name in enumerate(names):
        vals = np.array([np.nan if recalls[name].get(p) is None else recalls[name][p] for p in PARTS], float)
        ax.barh(y + (i - (n - 1) / 2) * h, np.nan_to_num(vals), height=h, label=name)
    ax.set_yticks(y, PARTS, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlim(0, 1)
    ax.set_xlabel("recall (fraction of the part's voxels labelled as it)")
    ax.grid(axis="x", alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    if title:
        ax.set_title(title, fontsize=9)
    return save_figure_atomic(fig, path)


# ---------------------------------------------------------------- real captures (training.plausibility)
def skeleton_over_masks_figure(path: Path, masks, cameras, joint_sets: dict, colours: dict | None = None,
                               title: str = "") -> Path:
    """PNG: each mask with every skeleton in ``joint_sets`` ({label: (17, 3) metres}) projected into it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from training.evaluate import save_figure_atomic

    n = len(masks)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.6), squeeze=False)
    for ax, m, cam in zip(axes[0], masks, cameras, strict=True):
        m = np.asarray(m, dtype=bool)
        ax.imshow(m, cmap="gray", vmin=0, vmax=1.6)
        ys, xs = np.nonzero(m)
        for k, (label, J) in enumerate(joint_sets.items()):
            uv = cam.project(np.asarray(J, dtype=np.float64))
            c = (colours or {}).get(label, f"C{k}")
            for a, b in LIMBS:
                ax.plot(uv[[a, b], 0], uv[[a, b], 1], "-", color=c, lw=2 if k == 0 else 1.2, alpha=0.9,
                        label=label if (a, b) == LIMBS[0] else None)
            ax.plot(uv[:, 0], uv[:, 1], ".", color=c, ms=3)
        if len(xs):
            pad = 0.15 * max(np.ptp(xs), np.ptp(ys)) + 10
            ax.set_xlim(xs.min() - pad, xs.max() + pad)
            ax.set_ylim(ys.max() + pad, ys.min() - pad)
        ax.set_title(cam.name, fontsize=7)
        ax.set_axis_off()
    axes[0][0].legend(fontsize=6, loc="lower left")
    if title:
        fig.suptitle(title, fontsize=9)
    return save_figure_atomic(fig, path)
