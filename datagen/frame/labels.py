"""Part labels of hull voxels: each voxel takes the part of its nearest posed mesh vertex.

Why nearest vertex (not a point-in-part test): the hull is bigger than the body (phantom volume between
limbs, carving at voxel resolution), so many voxels lie outside the mesh; the nearest surface vertex is
defined for all of them and is what the paper uses. Vertex labels come from the rest pose
(``BodyModel.labels``) and move with the skinned vertices. The search is compiled
(``_label_kernels``: each voxel's query starts from its lattice neighbour's answer): 7 ms where scipy's
tree takes 17 on a 24k-voxel hull; ``reference=True`` is scipy's default ``cKDTree``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def label_voxels(centres, vertices, vertex_labels, return_distance: bool = False, reference: bool = False):
    """centres (N, 3) metres, world; vertices (V, 3) posed mesh vertices, metres; vertex_labels (V,) int.

    Returns (N,) int8 part indices (``models.body.parts.PARTS``), and with ``return_distance`` also (N,)
    float64 distances to the nearest vertex, metres. An empty hull gives empty arrays.
    """
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    v = np.asarray(vertices, dtype=np.float64)
    lab = np.asarray(vertex_labels)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"label_voxels: vertices must be (V, 3) with V > 0, got {v.shape}")
    if lab.shape != (len(v),):
        raise ValueError(f"label_voxels: vertex_labels must be ({len(v)},), got {lab.shape}")
    if len(c) == 0:
        out = np.zeros(0, dtype=np.int8)
        return (out, np.zeros(0)) if return_distance else out
    if reference:
        dist, idx = cKDTree(v).query(c, k=1)
    else:
        from datagen.frame import _label_kernels as kern

        idx, d2 = kern.nearest(np.ascontiguousarray(c), *kern.build(v, kern.LEAF_SIZE))
        dist = np.sqrt(d2) if return_distance else None
    out = lab[idx].astype(np.int8)
    return (out, dist) if return_distance else out
