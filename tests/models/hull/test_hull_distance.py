"""Distance outside the visual hull (the fit's containment term)."""

import numpy as np
import pytest

from models.hull.distance import HullDistance
from models.hull.voxels import VoxelGrid


def _box(n=10, size=0.02):
    ijk = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)
    return VoxelGrid(np.zeros(3), size, ijk.astype(np.int32))


def test_zero_inside_and_the_distance_outside():
    hull = _box()                                             # a 0.2 m cube of 2 cm voxels at the origin
    d = HullDistance(hull)
    inside = np.random.default_rng(0).uniform(0.0, 0.2, (200, 3))
    assert np.all(d(inside) == 0)
    # 0.1 m beyond a face, level with a voxel centre: that centre is 0.11 m away (centres sit 1 cm in)
    far = np.array([[0.09, 0.09, 0.3], [-0.1, 0.09, 0.09]])
    np.testing.assert_allclose(d(far), 0.11 - np.sqrt(3) / 2 * 0.02, atol=1e-12)
    assert d(far[None]).shape == (1, 2) and d(far[0]).shape == ()
    # continuous across the surface: it rises from 0 as a point leaves the hull
    z = np.linspace(0.19, 0.26, 50)
    prof = d(np.c_[np.full(50, 0.1), np.full(50, 0.1), z])
    assert prof[0] == 0 and np.all(np.diff(prof) >= 0) and np.abs(np.diff(prof)).max() < 0.002


def test_tolerance_and_errors():
    hull = _box(4)
    assert HullDistance(hull, tolerance=0.0)(np.array([0.01, 0.01, 0.01])) == pytest.approx(0.0)
    assert HullDistance(hull, tolerance=0.0)(np.array([0.0, 0.0, 0.0])) == pytest.approx(np.sqrt(3) * 0.01)
    with pytest.raises(ValueError, match="tolerance"):
        HullDistance(hull, tolerance=float("nan"))
    with pytest.raises(ValueError, match="no voxels"):
        HullDistance(VoxelGrid(np.zeros(3), 0.02, np.zeros((0, 3), np.int32)))


def test_the_compiled_lookup_is_the_same_distance():
    """_distance_kernels.hull_outside (buckets of surface voxels + occupancy) = the KD-tree over every voxel."""
    rng = np.random.default_rng(1)
    ijk = np.unique(rng.integers(0, 12, (900, 3)), axis=0)              # a ragged blob with holes
    hull = VoxelGrid(np.array([0.3, -0.2, 0.1]), 0.015, ijk.astype(np.int32))
    d = HullDistance(hull)
    o, e = hull.origin, 12 * 0.015
    pts = np.concatenate([rng.uniform(o, o + e, (1500, 3)),            # in the box: inside, holes, gaps
                          rng.uniform(o - 0.1, o + e + 0.1, (1000, 3)),  # near
                          rng.uniform(o - 1.5, o + e + 1.5, (500, 3))])  # far, beyond the buckets' margin
    ref, got = d(pts), d.compiled(pts)
    assert (ref > 0).sum() > 1000 and (ref == 0).sum() > 50
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
