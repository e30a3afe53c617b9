"""A picture of the body labelled by part, front and side (docs/parts.png).

Matplotlib's painter's-algorithm polygons (faces sorted by depth, shaded by their normal) instead of a
renderer: it needs no GL context, so the picture can be made on any machine, and 27k triangles draw
in a few seconds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from models.body.parts import PARTS, palette


def _draw(ax, vertices, faces, face_colors, view: str) -> None:
    from matplotlib.collections import PolyCollection

    # view: 'front' looks along +Y (the body faces -Y); 'side' looks along -X (the body's left side).
    if view == "front":
        xy, depth = vertices[:, [0, 2]], vertices[:, 1]
    else:
        xy, depth = vertices[:, [1, 2]] * np.array([-1, 1]), -vertices[:, 0]
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    toward = np.array([0, -1, 0]) if view == "front" else np.array([1, 0, 0])
    shade = 0.35 + 0.65 * np.clip(n @ toward, 0, 1)
    order = np.argsort(-depth[faces].mean(axis=1))  # far first
    cols = face_colors[order] / 255.0 * shade[order, None]
    ax.add_collection(PolyCollection(xy[faces[order]], facecolors=cols, edgecolors="none"))
    ax.set_xlim(xy[:, 0].min() - 0.05, xy[:, 0].max() + 0.05)
    ax.set_ylim(xy[:, 1].min() - 0.05, xy[:, 1].max() + 0.05)
    ax.set_aspect("equal")
    ax.axis("off")
    ax.set_title(view)


def parts_picture(vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, out: Path) -> Path:
    """vertices (V, 3) metres, faces (F, 3), labels (V,) part index -> PNG at ``out`` (atomic)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    from models.store.files import write_bytes_atomic

    pal = palette()
    # A face takes the part of its first vertex: labels are constant over most faces.
    face_colors = pal[labels[faces[:, 0]]].astype(np.float64)
    fig, axes = plt.subplots(1, 3, figsize=(13, 8), gridspec_kw={"width_ratios": [3, 2, 1.6]})
    _draw(axes[0], vertices, faces, face_colors, "front")
    _draw(axes[1], vertices, faces, face_colors, "side")
    axes[2].axis("off")
    axes[2].legend(handles=[Patch(color=pal[i] / 255.0, label=p) for i, p in enumerate(PARTS)],
                   loc="center", fontsize=8, frameon=False)
    fig.suptitle("hullforge: 31 body parts on the mean PCA body (rest pose)")
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    out = Path(out)
    write_bytes_atomic(out, buf.getvalue())
    return out
