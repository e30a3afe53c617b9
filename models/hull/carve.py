"""Space carving: silhouettes + calibrated cameras -> visual hull voxels.

`carve` is the octree carver (cube footprints tested on integral images); `carve_dense` projects
every leaf centre and is the
reference it is tested against. Both return the same lattice (origin = bounds low corner,
cell = leaf_size), so their outputs compare index for index.

A voxel is in the hull iff its centre projects into the silhouette of every view (the dense rule).
The octree reaches the same answer faster: a cube whose footprint (bounding box of its 8 projected
corners, widened to every pixel it touches) holds no silhouette pixel in some view cannot contain a
kept centre, and one whose footprint is all silhouette in every view contains only kept centres.
For pinhole cameras the two are therefore identical; with lens distortion the corner bounding box is
an approximation and results may differ in cells next to the surface.

Outside the image counts as "not silhouette": a voxel a camera does not see is carved. That makes
the hull the part of the volume every camera sees, which is what a person half out of frame in one
view should give (rather than an unbounded cone). Choose ``bounds`` so that all cameras see the
capture volume.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np

from models.hull.camera import Camera
from models.hull.voxels import VoxelGrid

#: Default carving volume (metres, world frame): the ~3 x 3 m capture area, floor to 2.2 m.
DEFAULT_BOUNDS = (np.array([-1.5, -1.5, 0.0]), np.array([1.5, 1.5, 2.2]))
#: Most leaf cells per axis we accept (a guard against a leaf size in mm passed as metres).
MAX_CELLS_PER_AXIS = 4096

_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=np.int64)


def _validate(masks, cameras, bounds, leaf_size):
    """Check inputs once at the edge; return (bool masks, lo, hi, n cells per axis) or raise ValueError."""
    cameras = list(cameras)
    if not cameras:
        raise ValueError("carve: need at least one camera")
    if not all(isinstance(c, Camera) for c in cameras):
        raise ValueError("carve: 'cameras' must be models.hull.camera.Camera instances")
    if isinstance(masks, np.ndarray) and masks.ndim == 3:
        masks = list(masks)
    masks = list(masks)
    if len(masks) != len(cameras):
        raise ValueError(f"carve: got {len(masks)} masks for {len(cameras)} cameras; need one per camera")
    out = []
    for m, cam in zip(masks, cameras, strict=True):
        m = np.asarray(m)
        if m.shape != (cam.height, cam.width):
            raise ValueError(f"carve: mask for camera {cam.name!r} has shape {m.shape}, expected "
                             f"(height, width) = ({cam.height}, {cam.width})")
        if m.dtype != bool:
            if not np.issubdtype(m.dtype, np.number):
                raise ValueError(f"carve: mask for camera {cam.name!r} must be bool or numeric, "
                                 f"got {m.dtype}")
            if np.issubdtype(m.dtype, np.floating) and not np.all(np.isfinite(m)):
                raise ValueError(f"carve: mask for camera {cam.name!r} contains NaN or inf")
            m = m != 0
        out.append(m)
    lo, hi = DEFAULT_BOUNDS if bounds is None else bounds
    lo = np.asarray(lo, dtype=np.float64).reshape(-1)
    hi = np.asarray(hi, dtype=np.float64).reshape(-1)
    if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError(f"carve: 'bounds' must be two finite (3,) points (lo, hi) in metres, got {bounds!r}")
    if np.any(hi <= lo):
        raise ValueError(f"carve: 'bounds' needs hi > lo on every axis, got lo={lo}, hi={hi}")
    leaf_size = float(leaf_size)
    if not np.isfinite(leaf_size) or leaf_size <= 0:
        raise ValueError(f"carve: 'leaf_size' must be a positive number of metres, got {leaf_size!r}")
    n = np.maximum(np.ceil((hi - lo) / leaf_size - 1e-9), 1).astype(np.int64)
    if np.any(n > MAX_CELLS_PER_AXIS):
        raise ValueError(f"carve: leaf_size {leaf_size} m gives {n.tolist()} cells per axis "
                         f"(max {MAX_CELLS_PER_AXIS}); is it in metres?")
    box = lo + _CORNERS * (hi - lo)
    for cam in cameras:
        uv, z = cam.project(box, return_depth=True)
        if np.all(z <= 0):
            raise ValueError(f"carve: camera {cam.name!r} has the whole carving volume {lo}..{hi} behind it")
        if np.all(z > 0):
            umin, vmin = uv.min(axis=0)
            umax, vmax = uv.max(axis=0)
            if umax < -0.5 or vmax < -0.5 or umin > cam.width - 0.5 or vmin > cam.height - 0.5:
                raise ValueError(f"carve: camera {cam.name!r} sees none of the carving volume {lo}..{hi} "
                                 f"(it projects to u in [{umin:.0f}, {umax:.0f}], "
                                 f"v in [{vmin:.0f}, {vmax:.0f}], "
                                 f"image is {cam.width}x{cam.height})")
    return out, cameras, lo, hi, leaf_size, n


def _empty(lo, leaf_size, why: str) -> VoxelGrid:
    warnings.warn(f"carve: {why}; returning an empty hull", stacklevel=3)
    return VoxelGrid(lo, leaf_size, np.zeros((0, 3), dtype=np.int32))


def _centres_inside(points: np.ndarray, cam: Camera, mask: np.ndarray) -> np.ndarray:
    """(N,) bool: point projects in front of the camera onto a silhouette pixel (nearest pixel centre)."""
    uv, z = cam.project(points, return_depth=True)
    ok = z > 0
    uv = np.where(ok[:, None], uv, -1.0)
    col = np.floor(uv[:, 0] + 0.5)
    row = np.floor(uv[:, 1] + 0.5)
    ok &= (col >= 0) & (col < cam.width) & (row >= 0) & (row < cam.height)
    res = np.zeros(len(points), dtype=bool)
    res[ok] = mask[row[ok].astype(np.intp), col[ok].astype(np.intp)]
    return res


def _integral(mask: np.ndarray) -> np.ndarray:
    """(H+1, W+1) int32 summed-area table: S[r, c] = number of silhouette pixels in rows < r, cols < c."""
    S = np.zeros((mask.shape[0] + 1, mask.shape[1] + 1), dtype=np.int32)
    np.cumsum(np.cumsum(mask, axis=0, dtype=np.int32), axis=1, out=S[1:, 1:])
    return S


def _cube_states(lo_w: np.ndarray, ext: np.ndarray, cam: Camera,
                 S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For M axis-aligned cubes (low corner lo_w (M, 3) metres, edge lengths ext (M, 3) metres):
    (empty, full) (M,) bool in this view.

    Footprint = every pixel whose square meets the bounding box of the projected corners. Cubes with a
    corner at or behind the camera plane are neither (undecided from this view), unless all are.
    Corners are built in camera space as base + edge combinations, laid out (8, M) so that the min/max
    over corners runs along contiguous memory (both are ~2x faster than projecting (8M, 3) points).
    """
    R = cam.R
    base = lo_w @ R.T + cam.t  # (M, 3) camera coords of the low corner
    pc = [base[None, :, a] + _CORNERS[:, 0, None] * (ext[None, :, 0] * R[a, 0])
          + _CORNERS[:, 1, None] * (ext[None, :, 1] * R[a, 1])
          + _CORNERS[:, 2, None] * (ext[None, :, 2] * R[a, 2]) for a in range(3)]  # 3 x (8, M)
    z = pc[2]
    behind_any = np.any(z <= 0, axis=0)
    behind_all = np.all(z <= 0, axis=0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        zz = np.where(z > 0, z, 1.0)
        u, v = cam.normalized_to_pixels(pc[0] / zz, pc[1] / zz)
    u = np.clip(np.nan_to_num(u), -1e7, 1e7)
    v = np.clip(np.nan_to_num(v), -1e7, 1e7)
    c0 = np.floor(u.min(axis=0) + 0.5).astype(np.int64)
    c1 = np.floor(u.max(axis=0) + 0.5).astype(np.int64)
    r0 = np.floor(v.min(axis=0) + 0.5).astype(np.int64)
    r1 = np.floor(v.max(axis=0) + 0.5).astype(np.int64)
    area = (c1 - c0 + 1) * (r1 - r0 + 1)
    W, H = cam.width, cam.height
    cc0, cc1 = np.clip(c0, 0, W), np.clip(c1 + 1, 0, W)  # half-open clipped column range
    rr0, rr1 = np.clip(r0, 0, H), np.clip(r1 + 1, 0, H)
    count = S[rr1, cc1].astype(np.int64) - S[rr0, cc1] - S[rr1, cc0] + S[rr0, cc0]
    empty = ((count == 0) & ~behind_any) | behind_all
    full = (count == area) & ~behind_any
    return empty, full


def carve(masks: Sequence[np.ndarray], cameras: Sequence[Camera], bounds=None,
          leaf_size: float = 0.015, reference: bool = False) -> VoxelGrid:
    """Octree visual hull. masks: per camera (H, W) bool, row 0 at top; bounds: (lo, hi) (3,) metres
    or None for `DEFAULT_BOUNDS`; leaf_size: metres. Returns the hull on the lattice anchored at lo.

    Starts from one cube of 2^L leaves per side enclosing the bounds and refines level by level, every
    level vectorised over all its cubes: carve if the footprint is empty in any view, keep whole if
    full in all views, else split in 8. Cubes still undecided at leaf size are kept iff their centre
    projects into every silhouette (the `carve_dense` rule). Outside the image is "not silhouette"
    (see module docstring). An all-empty silhouette gives an empty hull and a warning.

    The levels run in compiled kernels (``_carve_kernels.octree_levels`` around ``cube_states``, the
    same operations per cube) when the views share one image size; ``reference=True`` runs the numpy
    version, kept for the comparison.
    """
    masks, cameras, lo, hi, leaf, n = _validate(masks, cameras, bounds, leaf_size)
    for m, cam in zip(masks, cameras, strict=True):
        if not m.any():
            return _empty(lo, leaf, f"silhouette of camera {cam.name!r} is empty")
    compiled = None if reference else _kernels(masks)
    if compiled is not None:
        tables = np.stack([compiled.integral_image(m) for m in masks])
        packed = (np.stack([c.R for c in cameras]), np.stack([c.t for c in cameras]),
                  np.stack([c.K for c in cameras]), np.stack([c.dist for c in cameras]),
                  np.array([bool(np.any(c.dist)) for c in cameras]),
                  np.array([[c.width, c.height] for c in cameras], dtype=np.int64), tables)
    else:
        tables = [_integral(m) for m in masks]
    L = int(np.ceil(np.log2(n.max()))) if n.max() > 1 else 0
    if compiled is not None:
        # Levels L .. 1 in one compiled call; a leaf's footprint holds the pixel its centre projects to,
        # so at leaf size the footprint tests can only agree with the centre rule that decides the
        # undecided leaves anyway: skip them.
        full, cubes = compiled.octree_levels(lo, n, leaf, L, *packed)
        ijk = np.concatenate([full, cubes[_inside_all(lo + (cubes + 0.5) * leaf, cameras, masks, compiled)]])
        return VoxelGrid(lo, leaf, compiled.lex_sorted(ijk.astype(np.int32)))  # = .sorted(), in linear time
    cubes = np.zeros((1, 3), dtype=np.int64)
    kept = []
    for level in range(L, -1, -1):
        s = 1 << level
        lo_idx = cubes * s
        cubes = cubes[np.all(lo_idx < n, axis=1)]  # cubes wholly past the bounds hold no leaf
        lo_idx = cubes * s
        if len(cubes) == 0:
            break
        lo_w = lo + lo_idx * leaf  # (M, 3) metres
        ext = (np.minimum(lo_idx + s, n) - lo_idx) * leaf  # clipped to the bounds
        undecided, full_all = _level_states(lo_w, ext, cameras, tables)
        if full_all.any():
            off = np.stack(np.meshgrid(*(np.arange(s),) * 3, indexing="ij"), -1).reshape(-1, 3)
            leaves = (lo_idx[full_all][:, None, :] + off[None]).reshape(-1, 3)
            kept.append(leaves[np.all(leaves < n, axis=1)])
        mixed = cubes[undecided & ~full_all]
        if level == 0:
            kept.append(mixed[_inside_all(lo + (mixed + 0.5) * leaf, cameras, masks)])
        else:
            cubes = (mixed[:, None, :] * 2 + _CORNERS[None]).reshape(-1, 3)
    ijk = np.concatenate(kept).astype(np.int32) if kept else np.zeros((0, 3), dtype=np.int32)
    return VoxelGrid(lo, leaf, ijk).sorted()


def _kernels(masks):
    """The compiled carve kernels when they can take these masks (one image size), else None."""
    if len({m.shape for m in masks}) != 1:
        return None
    from models._jit import kernels

    return kernels("models.hull._carve_kernels")


def _level_states(lo_w, ext, cameras, tables):
    """numpy cube tests of one level over every view: (undecided, full in all views) (M,)."""
    undecided = np.ones(len(lo_w), dtype=bool)
    full_all = np.ones(len(lo_w), dtype=bool)
    for cam, S in zip(cameras, tables, strict=True):
        idx = np.flatnonzero(undecided)
        empty, full = _cube_states(lo_w[idx], ext[idx], cam, S)
        undecided[idx[empty]] = False
        full_all[idx[empty]] = False
        full_all[idx[~full]] = False
    return undecided, full_all & undecided


def _inside_all(centres: np.ndarray, cameras, masks, compiled=None) -> np.ndarray:
    """(N,) bool: the centres (N, 3) project inside every silhouette (tested only while still inside).

    With ``compiled`` (``_carve_kernels``) the per-point steps after ``Camera.to_camera`` run in
    ``centres_in_mask``; the matrix product stays numpy's (BLAS), so every value is the reference's."""
    inside = np.ones(len(centres), dtype=bool)
    for cam, m in zip(cameras, masks, strict=True):
        idx = np.flatnonzero(inside)
        if compiled is None:
            inside[idx] = _centres_inside(centres[idx], cam, m)
        else:
            inside[idx] = compiled.centres_in_mask(cam.to_camera(centres[idx]), cam.K, cam.dist,
                                                   bool(np.any(cam.dist)), m)
    return inside


def carve_dense(masks: Sequence[np.ndarray], cameras: Sequence[Camera], bounds=None,
                leaf_size: float = 0.015, chunk: int = 1 << 20) -> VoxelGrid:
    """Reference carver: project every leaf centre into every view; same inputs/outputs as `carve`."""
    masks, cameras, lo, hi, leaf, n = _validate(masks, cameras, bounds, leaf_size)
    for m, cam in zip(masks, cameras, strict=True):
        if not m.any():
            return _empty(lo, leaf, f"silhouette of camera {cam.name!r} is empty")
    total = int(np.prod(n))
    kept = []
    for start in range(0, total, chunk):
        flat = np.arange(start, min(start + chunk, total))
        ijk = np.stack(np.unravel_index(flat, tuple(n)), axis=1)
        kept.append(ijk[_inside_all(lo + (ijk + 0.5) * leaf, cameras, masks)])
    return VoxelGrid(lo, leaf, np.concatenate(kept).astype(np.int32))
