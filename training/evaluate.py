"""Held-out scores: part accuracy and confusion (the paper's Fig. 5), orientation errors (its Table 1).

Pure functions over arrays plus the two kinds of plots; ``training.fit`` calls them on the val and
test splits and ``training.report`` lays them out. Orientation errors are the absolute *wrapped*
difference per axis (359 deg vs 1 deg is a 2 deg error), averaged over frames, in degrees.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from models.body.parts import N_PARTS, PARTS
from models.estimators.orientation import wrap_angle

__all__ = ["part_metrics", "orientation_metrics", "orientation_by_sequence", "plot_confusion",
           "plot_orientation", "save_figure_atomic"]

AXES = ("x", "y", "z")


def part_metrics(y_true, y_pred) -> dict:
    """Per-voxel accuracy overall and per part, and the (31, 31) confusion (rows: truth, row-normalised).

    y_true, y_pred: (n,) part indices. Per-part accuracy is recall (the confusion's diagonal);
    parts absent from ``y_true`` get None.
    """
    t = np.asarray(y_true, dtype=np.int64)
    p = np.asarray(y_pred, dtype=np.int64)
    counts = np.zeros((N_PARTS, N_PARTS), dtype=np.int64)
    np.add.at(counts, (t, p), 1)
    support = counts.sum(axis=1)
    cm = counts / np.maximum(support, 1)[:, None]
    per_part = {name: (float(cm[i, i]) if support[i] else None) for i, name in enumerate(PARTS)}
    present = support > 0
    return {
        "accuracy": float((t == p).mean()) if len(t) else float("nan"),
        "mean_part_accuracy": float(np.diag(cm)[present].mean()) if present.any() else float("nan"),
        "per_part": per_part,
        "support": support.tolist(),
        "confusion": cm,
        "n_voxels": int(len(t)),
    }


def orientation_metrics(true, pred) -> dict:
    """Mean absolute wrapped error about X, Y, Z in degrees, and their mean; true/pred (N, 3) radians."""
    err = np.degrees(np.abs(wrap_angle(np.asarray(pred, float) - np.asarray(true, float))))
    out = {f"error_deg_{a}": float(err[:, i].mean()) for i, a in enumerate(AXES)}
    out["error_deg_mean"] = float(err.mean())
    out["median_deg_z"] = float(np.median(err[:, 2]))
    out["n_frames"] = int(len(err))
    return out


def orientation_by_sequence(true, pred, subjects, sequences) -> dict:
    """``{"s<subject> <sequence>": orientation_metrics}`` per test sequence (the paper's Table 1 rows)."""
    keys = [f"s{int(s)} {q}" for s, q in zip(subjects, sequences, strict=True)]
    out = {}
    for k in sorted(set(keys)):
        m = np.array([kk == k for kk in keys])
        out[k] = orientation_metrics(np.asarray(true)[m], np.asarray(pred)[m])
    return out


def save_figure_atomic(fig, path) -> Path:
    """Save a matplotlib figure as PNG via a temp file and ``os.replace``; close it."""
    import io

    import matplotlib.pyplot as plt

    from models.store.files import write_bytes_atomic

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return write_bytes_atomic(path, buf.getvalue())


def plot_confusion(cm, path, title: str) -> Path:
    """The 31 x 31 row-normalised confusion as an image (like the paper's Fig. 5)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 8))
    im = ax.imshow(np.asarray(cm), cmap="viridis", vmin=0, vmax=1)
    ax.set_xticks(range(N_PARTS), PARTS, rotation=90, fontsize=7)
    ax.set_yticks(range(N_PARTS), PARTS, fontsize=7)
    ax.set_xlabel("predicted part")
    ax.set_ylabel("true part")
    ax.set_title(title)
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    return save_figure_atomic(fig, path)


def plot_orientation(frames, true, preds: dict, path, title: str) -> Path:
    """Ground truth vs predicted angle about X, Y, Z (degrees) over the frames of one sequence.

    frames: (N,) frame indices; true: (N, 3) radians; preds: {model name: (N, 3) radians}.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    order = np.argsort(frames)
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for i, ax in enumerate(axes):
        ax.plot(np.asarray(frames)[order], np.degrees(np.asarray(true)[order, i]), "k-", lw=2, label="ground truth")
        for name, p in preds.items():
            ax.plot(np.asarray(frames)[order], np.degrees(np.asarray(p)[order, i]), ".", ms=4, label=name)
        ax.set_ylabel(f"about {AXES[i].upper()} (deg)")
        ax.set_ylim(-185, 185)
    axes[0].legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("frame")
    axes[0].set_title(title)
    return save_figure_atomic(fig, path)
