"""Per-voxel hull features that depend on neither the yaw nor the rig: height and geodesic distances.

Why: the shape context is binned in a frame turned by the predicted yaw, so a yaw error turns every
voxel's descriptor. These features are computed from the hull's integer grid cells alone (translation
free, turning about the vertical leaves them unchanged): a hand stays at the end of a long path over the
hull from its centre whatever the heading. They cannot tell left from right; the shape context beside
them still can, so the part forest sees ``[shape context | these]`` (``part_inputs``).

Geodesics run over a graph of coarse cells (``cell`` voxels a side, 26-connected, edge = centre
distance). On the default set (15 mm voxels, ~25K per hull, 2000 samples) 3-voxel cells take ~5 ms of
CPU per frame, 2-voxel cells ~10 ms and the voxel graph ~60 ms; with the forest (val, predicted-yaw
contexts, block x4) 3-voxel cells score 75.6 %, 2-voxel 75.5 %, 4-voxel 74.9 % (contexts alone 75.0 %).
Extremities
are chosen by farthest-point sampling on the geodesic field from the cell nearest the hull's centroid:
first the farthest cell, then the cell farthest from the source and every extremity so far (head,
hands, feet on a standing body). Every choice breaks ties by cell order, which sorts cells by their
grid index, so the features do not depend on the order of the voxels. Cells off the largest connected
component (carving debris) use straight-line distances.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np

__all__ = ["VoxelFeatureConfig", "FEATURE_SETS", "BASELINE", "feature_names", "voxel_features", "part_inputs",
           "part_inputs_for", "feature_config_of", "input_width"]

#: Selectable per-voxel inputs of the part classifiers: the paper's shape contexts alone (the baseline),
#: or with the geodesic features appended.
BASELINE = "shape_context"
FEATURE_SETS = (BASELINE, "shape_context+geodesic")

_OFFSETS = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1) if (a, b, c) > (0, 0, 0)])
_LENGTHS = np.linalg.norm(_OFFSETS, axis=1)


@dataclass(frozen=True)
class VoxelFeatureConfig:
    """Settings of the geodesic features; they travel in a trained classifier like ``DescriptorConfig``.

    cell: geodesic graph cell edge, in voxels. n_extremities: extremities found by farthest-point
    sampling. repeat: copies of the feature block in the classifier's input; a forest testing 40 of
    ~1600 columns per node would otherwise draw one of 18 appended columns at 36 % of its nodes
    (measured on the default set's val split in docs: 1 copy lifts wrist recall far less than 4).
    """

    cell: int = 3
    n_extremities: int = 5
    repeat: int = 4

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"VoxelFeatureConfig: field {f.name!r} must be a positive integer, got {v!r}")

    @property
    def n_features(self) -> int:
        """Distinct features per voxel."""
        return 13 + self.n_extremities

    @property
    def dim(self) -> int:
        """Columns appended to a shape context row (the block repeated ``repeat`` times)."""
        return self.n_features * self.repeat

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> VoxelFeatureConfig:
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"VoxelFeatureConfig: unknown field(s) {sorted(unknown)}")
        return cls(**d)


def feature_names(config: VoxelFeatureConfig = VoxelFeatureConfig()) -> tuple[str, ...]:
    """Names of the ``n_features`` columns (one block). Lengths are in units of the hull's height H,
    except those ending in ``_m`` (metres: a hand is about as long on a short body as on a tall one);
    "nearest extremity" is the geodesically nearest one."""
    return ("height_m", "height", "geodesic_root", "geodesic_over_straight", "axis_distance",
            "geodesic_nearest_extremity", "nearest_extremity_height", "nearest_extremity_geodesic_root",
            "height_minus_nearest_extremity",
            *(f"geodesic_extremity_{k}_by_height" for k in range(config.n_extremities)),
            "geodesic_root_m", "geodesic_nearest_extremity_m", "nearest_extremity_geodesic_root_m", "hull_height_m")


def _graph(ijk: np.ndarray, cell: int):
    """Unique coarse cells (sorted by grid key), each voxel's cell, the 26-neighbour graph (cell units),
    both directions stored: ``dijkstra(directed=True)`` then skips symmetrising it on every call."""
    from scipy import sparse

    c = ijk // cell
    lo = c.min(axis=0) - 1
    c -= lo
    shape = c.max(axis=0) + 2                     # a free layer each side: neighbours never wrap
    strides = np.array([shape[1] * shape[2], shape[2], 1], dtype=np.int64)
    key = c @ strides
    ukey, inv = np.unique(key, return_inverse=True)
    n = len(ukey)
    index = np.full(int(np.prod(shape)), -1, dtype=np.int64)
    index[ukey] = np.arange(n)
    rows, cols, w = [], [], []
    for o, length in zip(_OFFSETS, _LENGTHS, strict=True):
        nb = index[ukey + int(o @ strides)]
        keep = nb >= 0
        rows.append(np.flatnonzero(keep))
        cols.append(nb[keep])
        w.append(np.full(len(cols[-1]), length))
    r, c_, w_ = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
    graph = sparse.csr_matrix((np.r_[w_, w_], (np.r_[r, c_], np.r_[c_, r])), shape=(n, n))
    cells = np.stack([ukey // strides[0], (ukey // strides[1]) % shape[1], ukey % shape[2]], axis=1) + lo
    return cells, inv.reshape(-1), graph


def voxel_features(ijk, voxel_size: float, rows=None,
                   config: VoxelFeatureConfig = VoxelFeatureConfig()) -> np.ndarray:
    """(n, config.n_features) float32 features of the hull's voxels ``rows`` (default: all).

    ijk: (N, 3) integer grid cells of the whole hull (``VoxelGrid.ijk``, a shard's ``voxels/ijk``);
    voxel_size: metres; rows: (n,) indices into ijk (repeats allowed). Z is up.
    """
    from scipy.sparse import csgraph

    ijk = np.asarray(ijk)
    if ijk.ndim != 2 or ijk.shape[1] != 3 or len(ijk) == 0 or not np.issubdtype(ijk.dtype, np.integer):
        raise ValueError(f"voxel_features: ijk must be a non-empty (N, 3) integer array, got {ijk.shape} {ijk.dtype}")
    ijk = ijk.astype(np.int64)
    vs = float(voxel_size)
    rows = np.arange(len(ijk)) if rows is None else np.asarray(rows, dtype=np.int64)
    cfg = config
    cells, inv, graph = _graph(ijk, cfg.cell)
    unit = cfg.cell * vs
    centres = (cells + 0.5) * unit                         # cell centres, grid frame, metres
    z = (ijk[:, 2] + 0.5) * vs
    zmin = z.min()
    height = z.max() - zmin + vs
    centroid = (ijk + 0.5).mean(axis=0) * vs
    _, comp = csgraph.connected_components(graph, directed=True, connection="strong")
    main = comp == np.bincount(comp).argmax()
    on = np.flatnonzero(main)
    src = int(on[np.argmin(((centres[on] - centroid) ** 2).sum(axis=1))])

    def geodesic(i: int) -> np.ndarray:
        d = csgraph.dijkstra(graph, directed=True, indices=i) * unit
        d[~main] = np.linalg.norm(centres[~main] - centres[i], axis=1)
        return d

    d_root = geodesic(src)
    reach = np.where(main, d_root, -np.inf)
    ext, d_ext = [], []
    axis = np.hypot(*(centres - centroid)[:, :2].T)
    for _ in range(cfg.n_extremities):
        # ties (common on a lattice) go to the highest cell, then the one nearest the vertical axis: a
        # choice that turning the hull about Z does not change
        tied = np.flatnonzero(reach >= reach.max() - 1e-9 * unit)
        e = int(tied[np.lexsort((axis[tied], -centres[tied, 2]))[0]])
        ext.append(e)
        d_ext.append(geodesic(e))
        reach = np.minimum(reach, d_ext[-1])
    ext_i = np.array(ext)
    by_height = np.lexsort((-d_root[ext_i], -centres[ext_i, 2]))     # ties in height: farther from the root first
    de = np.stack(d_ext, axis=1)[inv[rows]][:, by_height]           # (n, E), highest extremity first
    ext_z = centres[ext_i[by_height], 2]
    near = np.argmin(de, axis=1)
    r_cell = inv[rows]
    pts = (ijk[rows] + 0.5) * vs
    zr = pts[:, 2]
    straight = np.maximum(np.linalg.norm(pts - centres[src], axis=1), unit)
    d_near = de[np.arange(len(rows)), near]
    near_root = d_root[ext_i[by_height]][near]
    out = np.column_stack([
        zr - zmin, (zr - zmin) / height, d_root[r_cell] / height, d_root[r_cell] / straight,
        np.hypot(*(pts - centroid)[:, :2].T) / height,
        d_near / height, (ext_z[near] - zmin) / height, near_root / height, (zr - ext_z[near]) / height,
        de / height,
        d_root[r_cell], d_near, near_root, np.full(len(rows), height),
    ])
    return out.astype(np.float32)


def feature_config_of(part_model) -> VoxelFeatureConfig | None:
    """The geodesic feature settings a part classifier was trained with, or None (shape contexts alone)."""
    cfg = getattr(part_model, "voxel_features_", None)
    if cfg is None:
        return None
    return cfg if isinstance(cfg, VoxelFeatureConfig) else VoxelFeatureConfig.from_dict(dict(cfg))


def part_inputs(shape_contexts, ijk, voxel_size: float, rows, config: VoxelFeatureConfig | None) -> np.ndarray:
    """The part classifier's input rows: ``shape_contexts`` (n, D) of the voxels ``rows`` of the hull
    ``ijk``, with ``config``'s feature block appended ``repeat`` times; ``config`` None: the contexts alone
    (the paper's descriptors). One call serves training, the runtime and the evaluation alike."""
    sc = np.asarray(shape_contexts, dtype=np.float32)
    if config is None:
        return sc
    f = voxel_features(ijk, voxel_size, rows, config)
    if len(f) != len(sc):
        raise ValueError(f"part_inputs: {len(sc)} shape-context rows for {len(f)} voxel rows")
    return np.hstack([sc, *([f] * config.repeat)])


def input_width(part_model, sc_dim: int) -> int:
    """The input width of ``part_model`` given the runtime's shape-context width ``sc_dim``."""
    cfg = feature_config_of(part_model)
    return sc_dim + (0 if cfg is None else cfg.dim)


def part_inputs_for(part_model, shape_contexts, hull, rows) -> np.ndarray:
    """``part_inputs`` with the settings ``part_model`` was trained with (``voxel_features_``; none: the
    contexts unchanged), for the sampled voxels ``rows`` of ``hull`` (a ``VoxelGrid``): the one call the
    runtime makes between the shape contexts and ``part_model.predict_proba``."""
    cfg = feature_config_of(part_model)
    if cfg is None:
        return np.asarray(shape_contexts)
    return part_inputs(shape_contexts, hull.ijk, hull.size, rows, cfg)
