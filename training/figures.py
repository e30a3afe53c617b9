"""Pictures of pose results (the paper's Fig. 6 layout), kept out of the runtime package ``models``.

Pose pictures are laid out in pixels (:func:`pose_layout`) so that every view is large enough to judge by
eye whatever the number of cameras: a grid of at most :data:`MAX_COLUMNS` views a row, each cropped to the
person with square pixels, the fitted skeleton projected by that view's camera over its mask, and two 3D
panels (front and left side of the person, equal axis scaling, a floor grid).
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: Bones of the 17-joint skeleton drawn in pictures (H3.6M indices).
LIMBS = ((0, 1), (1, 2), (2, 3), (0, 4), (4, 5), (5, 6), (0, 7), (7, 8), (8, 9), (9, 10),
         (8, 11), (11, 12), (12, 13), (8, 14), (14, 15), (15, 16))
#: Side of each H3.6M joint as the person sees it: "L", "R" or "C" (pelvis, spine, neck, head).
JOINT_SIDE = ("C", "R", "R", "R", "L", "L", "L", "C", "C", "C", "C", "L", "L", "L", "R", "R", "R")
#: Skeleton colours by side, and the ground truth's; saturated, so they stand out of the grey masks.
SIDE_COLOURS = {"L": "#1f6fff", "R": "#ff2d20", "C": "#ffc800"}
TRUTH_COLOUR = "#19c24a"

MAX_COLUMNS = 4
#: Sizes in pixels at ``dpi=100`` (they scale with dpi): one view (portrait, like a standing person),
#: the gap between views, the outer margin, the title band, and the smallest side of a 3D panel.
CELL_PX = (260, 340)
GAP_PX = 6
MARGIN_PX = 10
HEADER_PX = 46
PANEL_3D_MIN_PX = 440
PANEL_3D_MAX_PX = 660
#: Grey levels of the view images: outside the frame, background, mask, mask covered by the hull's projection.
_OUTSIDE, _BACKGROUND, _MASK = (0, 0, 0), (34, 34, 34), (178, 178, 178)
_MASK_IN_HULL, _HULL_ONLY = (128, 138, 160), (52, 60, 92)
_FRAME = (128, 128, 128)
#: Colour by code (1: inside the frame) + 2 (mask) + 4 (hull's projection).
_CELL_LUT = np.array([_OUTSIDE, _BACKGROUND, _MASK, _MASK, _HULL_ONLY, _HULL_ONLY, _MASK_IN_HULL, _MASK_IN_HULL],
                     dtype=np.uint8)


@dataclass(frozen=True)
class ViewCell:
    """Where one view sits in the picture: ``rect`` (x, y, width, height) in PNG pixels from the top-left,
    showing the image window ``window`` (u0, v0, u1, v1) in that camera's pixels (same aspect: square pixels)."""

    rect: tuple[int, int, int, int]
    window: tuple[float, float, float, float]

    def to_png(self, uv) -> np.ndarray:
        """(N, 2) camera pixels (u, v) -> (N, 2) PNG coordinates (x, y), continuous (pixel k covers [k, k+1))."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        x, y, w, h = self.rect
        u0, v0, u1, v1 = self.window
        # the window is continuous: camera pixel k is centred on u = k, PNG pixel i on x = i + 0.5
        return np.stack([x + (uv[:, 0] - u0) / (u1 - u0) * w, y + (uv[:, 1] - v0) / (v1 - v0) * h], axis=1)


@dataclass(frozen=True)
class PoseLayout:
    """A pose picture's geometry: ``size`` (width, height) in pixels, one :class:`ViewCell` per view,
    ``panels`` the 3D panels' rects (front, side), ``rows`` x ``columns`` of the view grid."""

    size: tuple[int, int]
    views: tuple[ViewCell, ...]
    panels: tuple[tuple[int, int, int, int], ...]
    rows: int
    columns: int
    dpi: int


def _crop_window(mask, points, aspect: float) -> tuple[float, float, float, float]:
    """The image window around the mask's person and the projected ``points``, padded, widened or heightened
    to ``aspect`` (width / height) about its centre; the whole image if there is nothing to frame."""
    h_img, w_img = mask.shape
    ys, xs = np.nonzero(mask)
    us = [xs.astype(np.float64)] if len(xs) else []
    vs = [ys.astype(np.float64)] if len(ys) else []
    for p in points:
        p = p[np.all(np.isfinite(p), axis=1)]
        if len(p):
            us.append(p[:, 0])
            vs.append(p[:, 1])
    if us:
        u = np.concatenate(us)
        v = np.concatenate(vs)
        lo = np.array([max(u.min(), -w_img), max(v.min(), -h_img)])     # a joint far off-frame does not
        hi = np.array([min(u.max(), 2 * w_img), min(v.max(), 2 * h_img)])  # shrink the person to a dot
        pad = 0.08 * float(np.max(hi - lo)) + 8.0
        lo, hi = lo - pad, hi + pad
    else:
        lo, hi = np.array([-0.5, -0.5]), np.array([w_img - 0.5, h_img - 0.5])
    c, size = (lo + hi) / 2, hi - lo
    if size[0] / size[1] < aspect:
        size[0] = size[1] * aspect
    else:
        size[1] = size[0] / aspect
    return float(c[0] - size[0] / 2), float(c[1] - size[1] / 2), float(c[0] + size[0] / 2), float(c[1] + size[1] / 2)


def _project_all(cameras, joint_sets) -> list[list[np.ndarray]]:
    if cameras is None:
        return []
    return [[cam.project(np.asarray(J, dtype=np.float64)) for J in joint_sets if J is not None] for cam in cameras]


def pose_layout(masks, cameras=None, joint_sets=(), dpi: int = 100, with_3d: bool = True) -> PoseLayout:
    """The pixel layout of :func:`pose_figure` for these masks (and the skeletons ``joint_sets`` that the crop
    keeps in view, projected by ``cameras``): rows of at most :data:`MAX_COLUMNS` views, each
    ``CELL_PX`` (scaled by dpi / 100); the 3D panels right of the grid, stacked if it has two rows or more."""
    s = dpi / 100.0
    cw, ch = round(CELL_PX[0] * s), round(CELL_PX[1] * s)
    gap, margin, header = round(GAP_PX * s), round(MARGIN_PX * s), round(HEADER_PX * s)
    n = 0 if masks is None else len(masks)
    cols = min(MAX_COLUMNS, n)
    rows = math.ceil(n / MAX_COLUMNS) if n else 0
    proj = _project_all(cameras, joint_sets)
    views = []
    for i in range(n):
        r, c = divmod(i, MAX_COLUMNS)
        rect = (margin + c * (cw + gap), header + r * (ch + gap), cw, ch)
        m = np.asarray(masks[i], dtype=bool)
        views.append(ViewCell(rect, _crop_window(m, proj[i] if proj else [], cw / ch)))
    grid_w = cols * cw + max(cols - 1, 0) * gap
    grid_h = rows * ch + max(rows - 1, 0) * gap
    panels = []
    if with_3d:
        x0 = margin + (grid_w + 3 * gap if n else 0)
        lo, hi = round(PANEL_3D_MIN_PX * s), round(PANEL_3D_MAX_PX * s)
        if rows >= 2:
            side = int(min(hi, max(lo, (grid_h - gap) // 2)))
            panels = [(x0, header, side, side), (x0, header + side + gap, side, side)]
        else:
            side = int(max(lo, min(hi, ch)))
            panels = [(x0, header, side, side), (x0 + side + gap, header, side, side)]
    right = max([margin + grid_w] + [p[0] + p[2] for p in panels]) + margin
    bottom = max([header + grid_h] + [p[1] + p[3] for p in panels]) + margin
    return PoseLayout((int(right), int(bottom)), tuple(views), tuple(panels), rows, cols, dpi)


def _cell_pixels(cell: ViewCell) -> tuple[np.ndarray, np.ndarray]:
    """Camera pixel coordinates (u of each column, v of each row) at the centres of the cell's PNG pixels."""
    x, y, w, h = cell.rect
    u0, v0, u1, v1 = cell.window
    return u0 + (np.arange(w) + 0.5) / w * (u1 - u0), v0 + (np.arange(h) + 0.5) / h * (v1 - v0)


def _hull_in_cell(hull, cam, cell: ViewCell) -> np.ndarray:
    """(h, w) bool: the hull's voxels splatted into the cell at the picture's resolution (each voxel a square
    of its projected size): all the picture can show, and 8x cheaper than splatting at the camera's size."""
    from scipy import ndimage

    x, y, w, h = cell.rect
    uv, z = cam.project(hull.centres(), return_depth=True)
    ok = (z > 0) & np.all(np.isfinite(uv), axis=1)
    xy = cell.to_png(uv[ok]) - (x, y)
    scale = w / (cell.window[2] - cell.window[0])                       # picture pixels per camera pixel
    half = np.ceil(0.5 * cam.K[0, 0] * hull.size / z[ok] * scale - 0.5).astype(np.int64).clip(0, 64)
    col, row = np.floor(xy[:, 0]).astype(np.int64), np.floor(xy[:, 1]).astype(np.int64)
    out = np.zeros((h, w), dtype=bool)
    for r in np.unique(half):                     # a square of side 2r + 1: max filters along rows, columns
        sel = half == r
        img = np.zeros((h + 2 * r, w + 2 * r), dtype=np.uint8)
        c, rr = col[sel] + r, row[sel] + r
        keep = (c >= 0) & (c < w + 2 * r) & (rr >= 0) & (rr < h + 2 * r)
        img[rr[keep], c[keep]] = 1
        if r > 0:
            img = ndimage.maximum_filter1d(ndimage.maximum_filter1d(img, 2 * r + 1, axis=0), 2 * r + 1, axis=1)
        out |= img[r:r + h, r:r + w].astype(bool)
    return out


def _cell_image(mask, cell: ViewCell, hull_mask=None) -> tuple[np.ndarray, np.ndarray]:
    """(h, w, 3) uint8: the view inside the cell's window at the picture's resolution (nearest pixel),
    and the (h, w) mask it shows."""
    h_img, w_img = mask.shape
    us, vs = _cell_pixels(cell)
    cols, rows = np.floor(us + 0.5).astype(np.int64), np.floor(vs + 0.5).astype(np.int64)
    cin, rin = (cols >= 0) & (cols < w_img), (rows >= 0) & (rows < h_img)
    frame = np.outer(rin, cin)
    m = mask[np.ix_(rows.clip(0, h_img - 1), cols.clip(0, w_img - 1))] & frame
    code = frame.astype(np.uint8) + 2 * m
    if hull_mask is not None:
        code += 4 * hull_mask
    rgb = _CELL_LUT[code]
    return rgb, m


def _clip_segments(seg: np.ndarray, rect, inset: float = 0.0) -> np.ndarray:
    """(N, 2, 2) segments clipped to ``rect`` (x, y, w, h) shrunk by ``inset`` on every side (Liang-Barsky);
    the ones outside it dropped."""
    x, y, w, h = rect[0] + inset, rect[1] + inset, rect[2] - 2 * inset, rect[3] - 2 * inset
    p0, d = seg[:, 0], seg[:, 1] - seg[:, 0]
    t0, t1 = np.zeros(len(seg)), np.ones(len(seg))
    with np.errstate(divide="ignore", invalid="ignore"):
        for k, lo, hi in ((0, x, x + w), (1, y, y + h)):
            for q, p in ((p0[:, k] - lo, -d[:, k]), (hi - p0[:, k], d[:, k])):
                r = q / p
                t0 = np.where(p < 0, np.maximum(t0, r), t0)
                t1 = np.where(p > 0, np.minimum(t1, r), t1)
                t1 = np.where((p == 0) & (q < 0), -1.0, t1)
    keep = t0 <= t1
    return np.stack([p0 + t0[:, None] * d, p0 + t1[:, None] * d], axis=1)[keep]


def _limb_colours(colour=None) -> list:
    return [colour or SIDE_COLOURS[JOINT_SIDE[b]] for _, b in LIMBS]


def _grid_views(fig, layout: PoseLayout, masks, cameras, skeletons, hull=None):
    """Draw each view: the mask (and the hull's projection) into the returned (H, W, 4) canvas, and every
    skeleton of ``skeletons`` ((joints, limb colours, joint colours or None, line width), drawn in that order)
    projected by the view's camera, on one overlay axes in picture pixels (one artist per skeleton, not one
    axes per view: 20 axes cost more than the rest of the picture)."""
    from matplotlib import patheffects
    from matplotlib.collections import LineCollection

    W, H = layout.size
    canvas = np.zeros((H, W, 4), dtype=np.uint8)                # transparent outside the cells
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_axis_off()
    ax.patch.set_visible(False)
    ax.set_xlim(0, W)
    ax.set_ylim(H, 0)
    layers = [([], [], [], []) for _ in skeletons]                # segments, their colours, dots, dot colours
    for i, cell in enumerate(layout.views):
        m = np.asarray(masks[i], dtype=bool)
        hm = _hull_in_cell(hull, cameras[i], cell) if hull is not None and cameras is not None else None
        x, y, w, h = cell.rect
        img, m_cell = _cell_image(m, cell, hm)
        img[[0, -1], :] = img[:, [0, -1]] = _FRAME                 # a one-pixel frame
        canvas[y:y + h, x:x + w, :3], canvas[y:y + h, x:x + w, 3] = img, 255
        label = cameras[i].name if cameras is not None else f"view {i + 1}"
        if hm is not None:                       # at the picture's resolution: what the reader sees
            inter, union = np.count_nonzero(m_cell & hm), np.count_nonzero(m_cell | hm)
            label += f"  hull IoU {inter / union:.2f}" if union else ""
        ax.text(x + 5, y + 4, label, ha="left", va="top", fontsize=7.5, color="white", clip_on=True,
                bbox=dict(boxstyle="square,pad=0.2", fc="black", ec="none", alpha=0.6), zorder=6)
        if cameras is None:
            continue
        for (J, limb_cols, joint_cols, lw), (segs, cols, dots, dcols) in zip(skeletons, layers, strict=True):
            cap = (lw + 1.8) / 2 * layout.dpi / 72                  # a line's round end reaches this far
            xy = cell.to_png(cameras[i].project(np.asarray(J, dtype=np.float64)))
            ok = np.all(np.isfinite(xy), axis=1)
            limbs = [k for k, (a, b) in enumerate(LIMBS) if ok[a] and ok[b]]
            seg = np.array([xy[list(LIMBS[k])] for k in limbs]).reshape(-1, 2, 2)
            for k, s in zip(limbs, seg, strict=True):
                c = _clip_segments(s[None], cell.rect, cap)
                if len(c):
                    segs.append(c[0])
                    cols.append(limb_cols[k])
            inside = ok & (xy[:, 0] >= x) & (xy[:, 0] <= x + w) & (xy[:, 1] >= y) & (xy[:, 1] <= y + h)
            if joint_cols is not None:
                dots.extend(xy[inside])
                dcols.extend(joint_cols[j] for j in np.flatnonzero(inside))
    for (_, _, _, lw), (segs, cols, dots, dcols) in zip(skeletons, layers, strict=True):
        effects = [patheffects.Stroke(linewidth=lw + 1.8, foreground="black"), patheffects.Normal()] \
            if lw >= 2 else []                                     # thin: secondary, unframed
        if segs:
            ax.add_collection(LineCollection(segs, colors=cols, linewidths=lw, capstyle="round", zorder=4,
                                             path_effects=effects))
        if dots:
            d = np.asarray(dots)
            ax.scatter(d[:, 0], d[:, 1], s=lw * 7, c=dcols, edgecolors="black", linewidths=0.6, zorder=5)
    return canvas


def _facing_azimuth(J) -> float:
    """Matplotlib azimuth (degrees) of a viewer in front of the skeleton: facing = (left - right) x up."""
    J = np.asarray(J, dtype=np.float64)
    left = (J[11] - J[14]) + (J[4] - J[1])
    f = np.cross(left, [0.0, 0.0, 1.0])
    if not np.all(np.isfinite(f)) or np.hypot(f[0], f[1]) < 1e-9:
        return -90.0
    return float(np.degrees(np.arctan2(f[1], f[0])))


def _draw_3d(fig, layout: PoseLayout, result, truth, max_hull_points: int = 6000):
    """Front and left-side views of the skeleton(s) over the hull (grey) and its sampled voxels (coloured by
    predicted part): orthographic, one scale on all three axes, a floor grid at z = 0."""
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    from models.body.parts import palette

    centres = result.hull.centres()
    ghost = centres[:: max(1, math.ceil(len(centres) / max_hull_points))]
    pts = centres[result.sample_index]
    col = palette()[np.argmax(result.probabilities, axis=1)] / 255.0
    every = [centres, result.joints] + [J for J in (truth, result.joints_before) if J is not None]
    allp = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in every])
    allp = allp[np.all(np.isfinite(allp), axis=1)]
    lo, hi = allp.min(0), allp.max(0)
    lo[2] = min(lo[2], 0.0)                                    # the floor (z = 0) stays in view
    c = (lo + hi) / 2
    rxy = 0.5 * float(np.max(hi[:2] - lo[:2])) + 0.25           # the footprint and 25 cm around it
    zlo, zhi = lo[2] - 0.02, hi[2] + 0.05
    grid_m = 0.25 if rxy < 0.75 else 0.5
    g = np.arange(math.ceil((c[0] - rxy) / grid_m), math.floor((c[0] + rxy) / grid_m) + 1) * grid_m
    h = np.arange(math.ceil((c[1] - rxy) / grid_m), math.floor((c[1] + rxy) / grid_m) + 1) * grid_m
    floor = ([[(x, c[1] - rxy, 0), (x, c[1] + rxy, 0)] for x in g]
             + [[(c[0] - rxy, y, 0), (c[0] + rxy, y, 0)] for y in h])
    azim = _facing_azimuth(result.joints)
    limb_cols = _limb_colours()
    W, H = layout.size
    for rect, (name, az) in zip(layout.panels, (("front", azim), ("left side", azim + 90.0)), strict=True):
        x, y, w, hh = rect
        ax = fig.add_axes((x / W, 1 - (y + hh) / H, w / W, hh / H), projection="3d", computed_zorder=False)
        ax.set_proj_type("ortho")
        ax.add_collection3d(Line3DCollection(floor, colors="0.6", linewidths=0.9, zorder=0))
        ax.scatter(*ghost.T, c="0.5", s=5, alpha=0.1, depthshade=False, zorder=1, linewidths=0)
        ax.scatter(*pts.T, c=col, s=9, alpha=0.6, depthshade=False, zorder=2, linewidths=0)
        if result.joints_before is not None:
            J = result.joints_before
            ax.add_collection3d(Line3DCollection([J[[a, b]] for a, b in LIMBS], colors="0.3", linewidths=1.2,
                                                 linestyles="--", zorder=3))
        if truth is not None:
            ax.add_collection3d(Line3DCollection([truth[[a, b]] for a, b in LIMBS], colors=TRUTH_COLOUR,
                                                 linewidths=2.6, zorder=4))
        J = result.joints
        ax.add_collection3d(Line3DCollection([J[[a, b]] for a, b in LIMBS], colors=limb_cols, linewidths=3.2,
                                             zorder=5))
        ax.scatter(*J.T, c=[SIDE_COLOURS[s] for s in JOINT_SIDE], s=24, edgecolors="black", linewidths=0.6,
                   depthshade=False, zorder=6)
        ax.set_xlim(c[0] - rxy, c[0] + rxy)
        ax.set_ylim(c[1] - rxy, c[1] + rxy)
        ax.set_zlim(zlo, zhi)
        ax.set_box_aspect((2 * rxy, 2 * rxy, zhi - zlo), zoom=1.05)   # equal metres per pixel on every axis
        ax.view_init(elev=8, azim=az)
        ax.set_axis_off()
        ax.text2D(0.02, 0.98, f"{name} (azimuth {((az + 180) % 360) - 180:.0f}\u00b0), floor grid {grid_m:g} m",
                  transform=ax.transAxes, ha="left", va="top", fontsize=9)


def _pose_handles(truth: bool, before: bool, hull: bool) -> list:
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=SIDE_COLOURS["L"], lw=3, label="left"),
               Line2D([], [], color=SIDE_COLOURS["R"], lw=3, label="right"),
               Line2D([], [], color=SIDE_COLOURS["C"], lw=3, label="spine, head")]
    if truth:
        handles.append(Line2D([], [], color=TRUTH_COLOUR, lw=3, label="ground truth"))
    if before:
        handles.append(Line2D([], [], color="0.3", lw=1.2, ls="--", label="part centres (before fit, 3D)"))
    if hull:
        handles.append(Line2D([], [], color=np.array(_MASK_IN_HULL) / 255, lw=7, label="mask inside the hull's "
                              "projection"))
        handles.append(Line2D([], [], color=np.array(_MASK) / 255, lw=7, label="mask outside it"))
    return handles


def _header(fig, layout: PoseLayout, handles, title: str) -> None:
    """The title and, under it, the legend, in the band above the views."""
    W, H = layout.size
    s = layout.dpi / 100
    x = MARGIN_PX * s / W
    if title:
        fig.text(x, 1 - 6 * s / H, title, ha="left", va="top", fontsize=10)
    if handles:
        fig.legend(handles=handles, loc="upper left", bbox_to_anchor=(x, 1 - 24 * s / H), ncol=len(handles),
                   fontsize=8, frameon=False, handlelength=2.0, columnspacing=1.4, borderaxespad=0)


def _save(fig, path: Path, under=None) -> Path:
    """Draw ``fig`` (transparent background) over ``under`` ((H, W, 4) uint8, alpha 0 where the figure's
    white shows) and write the PNG atomically; compositing here keeps matplotlib from resampling the views."""
    import matplotlib.pyplot as plt
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from PIL import Image

    from models.store.files import write_bytes_atomic

    fig.patch.set_alpha(0.0)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    top = np.asarray(canvas.buffer_rgba())
    plt.close(fig)
    a = top[..., 3:4].astype(np.uint16)
    base = np.full(top.shape[:2] + (3,), 255, np.uint16)
    if under is not None:                                      # the views are opaque, the rest transparent
        base = np.where(under[..., 3:4] > 0, under[..., :3], base).astype(np.uint16)
    rgb = ((top[..., :3] * a + base * (255 - a) + 127) // 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(rgb, "RGB").save(buf, format="PNG", compress_level=3)
    return write_bytes_atomic(path, buf.getvalue())


def pose_figure(path: Path, result, masks=None, truth=None, title: str = "", cameras=None, dpi: int = 100,
                hull_projection: bool = True) -> Path:
    """PNG (written atomically): each view's mask with the fitted skeleton projected by its camera over it
    (left blue, right red, spine yellow; ground truth green if given; the hull's projection tinted), in
    rows of at most four views, and the skeleton with the hull's sampled voxels (coloured by predicted part)
    seen from the person's front and left side, like the paper's Fig. 6. Without ``cameras`` the views show
    the masks only. Layout: :func:`pose_layout`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if cameras is not None and masks is not None and len(cameras) != len(masks):
        raise ValueError(f"pose_figure: {len(masks)} masks but {len(cameras)} cameras")
    truth = None if truth is None else np.asarray(truth, dtype=np.float64)
    layout = pose_layout(masks, cameras, [result.joints, truth], dpi=dpi)
    W, H = layout.size
    fig = plt.figure(figsize=(W / dpi, H / dpi), dpi=dpi)
    under = None
    if masks is not None:
        skeletons = []
        if truth is not None:
            skeletons.append((truth, _limb_colours(TRUTH_COLOUR), None, 2.0))
        skeletons.append((result.joints, _limb_colours(), [SIDE_COLOURS[s] for s in JOINT_SIDE], 2.4))
        under = _grid_views(fig, layout, masks, cameras, skeletons, hull=result.hull if hull_projection else None)
    _draw_3d(fig, layout, result, truth)
    handles = _pose_handles(truth is not None, result.joints_before is not None,
                            hull_projection and cameras is not None and masks is not None)
    _header(fig, layout, handles, title)
    return _save(fig, path, under)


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
                               title: str = "", dpi: int = 100) -> Path:
    """PNG: each mask with every skeleton in ``joint_sets`` ({label: (17, 3) metres}, one colour each, the
    first drawn thickest) projected into it, in the grid of :func:`pose_layout` (no 3D panels)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    sets = [(label, np.asarray(J, dtype=np.float64)) for label, J in joint_sets.items()]
    layout = pose_layout(masks, cameras, [J for _, J in sets], dpi=dpi, with_3d=False)
    W, H = layout.size
    fig = plt.figure(figsize=(W / dpi, H / dpi), dpi=dpi)
    colour = [(colours or {}).get(label, f"C{k}") for k, (label, _) in enumerate(sets)]
    skeletons = [(J, _limb_colours(c), [c] * len(J), 2.4 if k == 0 else 1.3)
                 for k, ((_, J), c) in enumerate(zip(sets, colour, strict=True))]
    under = _grid_views(fig, layout, masks, cameras, skeletons[::-1])       # the first set on top
    handles = [Line2D([], [], color=c, lw=3, label=label) for (label, _), c in zip(sets, colour, strict=True)]
    _header(fig, layout, handles, title)
    return _save(fig, path, under)
