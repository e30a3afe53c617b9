import warnings

import numpy as np
import pytest
from scipy import ndimage

from models.hull.camera import Camera, look_at
from models.hull.carve import carve, carve_dense
from models.hull.voxels import VoxelGrid
from models.offline.camera_rigs import default_rig
from tests.shared_paths import SHARED, requires_shared

BOUNDS = (np.array([-0.6, -0.6, 0.4]), np.array([0.6, 0.6, 1.6]))
LEAF = 0.03
DINO = "silhouettes/middlebury_dinoSparseRing"


def _rays(cam):
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1)
    d = np.linalg.solve(cam.K, pix.T).T @ cam.R  # R^T K^-1 [u v 1]: world ray through each pixel centre
    return cam.center, d / np.linalg.norm(d, axis=1, keepdims=True)


def sphere_mask(cam, c, r):
    o, d = _rays(cam)
    oc = np.asarray(c) - o
    t = d @ oc
    return ((oc @ oc - t * t <= r * r) & (t > 0)).reshape(cam.height, cam.width)


def box_mask(cam, lo, hi):
    o, d = _rays(cam)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (np.asarray(lo) - o) / d, (np.asarray(hi) - o) / d
    tn = np.nanmax(np.minimum(t1, t2), axis=1)
    tf = np.nanmin(np.maximum(t1, t2), axis=1)
    return ((tn <= tf) & (tf > 0)).reshape(cam.height, cam.width)


def as_set(g: VoxelGrid):
    return set(map(tuple, g.ijk.tolist()))


def test_voxelgrid_basics():
    g = VoxelGrid([0.0, 0.0, 0.0], 0.5, [[0, 0, 0], [1, 2, 3]])
    np.testing.assert_allclose(g.centres(), [[0.25, 0.25, 0.25], [0.75, 1.25, 1.75]])
    assert len(g) == 2 and g.ijk.dtype == np.int32 and g.volume == pytest.approx(0.25)
    assert g.to_dense().sum() == 2
    with pytest.raises(ValueError, match="size"):
        VoxelGrid([0, 0, 0], 0.0, [[0, 0, 0]])
    with pytest.raises(ValueError, match="ijk"):
        VoxelGrid([0, 0, 0], 1.0, [[0.5, 0, 0]])


@pytest.mark.parametrize("shape", ["sphere", "box"])
def test_octree_equals_dense_pinhole(shape):
    cams = default_rig()
    if shape == "sphere":
        masks = [sphere_mask(c, (0.07, -0.11, 1.02), 0.33) for c in cams]
    else:
        masks = [box_mask(c, (-0.31, -0.2, 0.55), (0.22, 0.27, 1.43)) for c in cams]
    oct_, dense = carve(masks, cams, BOUNDS, LEAF), carve_dense(masks, cams, BOUNDS, LEAF)
    numpy_oct = carve(masks, cams, BOUNDS, LEAF, reference=True)
    assert 500 < len(dense) < 40**3 // 2
    # For pinhole cameras the footprint test is conservative both ways, so the hulls are identical:
    # the compiled octree, the numpy octree and the dense rule, cell for cell in the same sorted order.
    assert as_set(oct_) == as_set(dense)
    np.testing.assert_array_equal(oct_.ijk, dense.sorted().ijk)
    np.testing.assert_array_equal(numpy_oct.ijk, oct_.ijk)
    np.testing.assert_array_equal(oct_.origin, BOUNDS[0])


def test_sorted_is_lexicographic():
    rng = np.random.default_rng(0)
    ijk = rng.integers(-5, 300, size=(5000, 3))
    g = VoxelGrid([0, 0, 0], 0.1, ijk).sorted()
    order = np.lexsort((ijk[:, 2], ijk[:, 1], ijk[:, 0]))
    np.testing.assert_array_equal(g.ijk, ijk[order])


def test_hull_contains_object_and_is_near_it():
    cams = default_rig()
    c, r = np.array([0.0, 0.1, 1.0]), 0.3
    g = carve([sphere_mask(cam, c, r) for cam in cams], cams, BOUNDS, LEAF)
    dist = np.linalg.norm(g.centres() - c, axis=1)
    lo, hi = BOUNDS
    n = np.ceil((hi - lo) / LEAF - 1e-9).astype(int)
    all_ijk = np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), -1).reshape(-1, 3)
    inside = all_ijk[np.linalg.norm(lo + (all_ijk + 0.5) * LEAF - c, axis=1) < r - LEAF]
    assert as_set(VoxelGrid(lo, LEAF, inside)) <= as_set(g)  # visual hull contains the object
    assert dist.max() < r * 1.5  # 4 views: the hull bulges, but stays near the sphere
    assert len(g) < 2.0 * (4 / 3 * np.pi * r**3) / LEAF**3


def test_octree_vs_dense_with_distortion_differs_only_at_surface():
    cams = []
    for c in default_rig():
        cams.append(Camera(c.name, c.K, c.R, c.t, [-0.25, 0.1, 0.002, -0.001, 0.0], c.width, c.height))
    masks = [sphere_mask(c, (0.0, 0.0, 1.0), 0.35) for c in cams]  # masks: pinhole render, any shape
    a, b = carve(masks, cams, BOUNDS, LEAF), carve_dense(masks, cams, BOUNDS, LEAF)
    diff = np.array(sorted(as_set(a) ^ as_set(b)), dtype=int).reshape(-1, 3)
    occ = b.to_dense(tuple(np.ceil((BOUNDS[1] - BOUNDS[0]) / LEAF - 1e-9).astype(int)))
    grown = ndimage.binary_dilation(occ, np.ones((3, 3, 3), bool))
    shrunk = ndimage.binary_erosion(occ, np.ones((3, 3, 3), bool))
    surface = grown & ~shrunk
    assert len(diff) < 0.05 * len(b)
    assert all(surface[tuple(d)] for d in diff), "octree and dense differ away from the surface"


def test_bad_inputs():
    cams = default_rig()
    masks = [sphere_mask(c, (0, 0, 1), 0.3) for c in cams]
    with pytest.raises(ValueError, match=r"camera 'C2'.*\(480, 640\)"):
        carve([masks[0], masks[1][:, :-1], masks[2], masks[3]], cams, BOUNDS, LEAF)
    with pytest.raises(ValueError, match="one per camera"):
        carve(masks[:3], cams, BOUNDS, LEAF)
    c0 = cams[0]
    away = Camera("away", c0.K, c0.R, -c0.R @ np.array([-9.0, 0.0, 1.0]), width=640, height=480)
    with pytest.raises(ValueError, match="'away'.*behind"):
        carve(masks, cams[:3] + [away], BOUNDS, LEAF)
    aside = look_at([3.0, -3.0, 1.0], [3.0, 0.0, 1.0], name="aside")  # volume in front but out of frame
    with pytest.raises(ValueError, match="'aside'.*sees none"):
        carve(masks, cams[:3] + [aside], BOUNDS, LEAF)
    nan_mask = masks[0].astype(float)
    nan_mask[0, 0] = np.nan
    with pytest.raises(ValueError, match="'C1'.*NaN"):
        carve([nan_mask] + masks[1:], cams, BOUNDS, LEAF)
    with pytest.raises(ValueError, match="bounds"):
        carve(masks, cams, (BOUNDS[1], BOUNDS[0]), LEAF)
    with pytest.raises(ValueError, match="bounds"):
        carve(masks, cams, ([np.nan, 0, 0], [1, 1, 1]), LEAF)
    with pytest.raises(ValueError, match="leaf_size"):
        carve(masks, cams, BOUNDS, 15.0 * 1e-6)
    with pytest.warns(UserWarning, match="'C3' is empty"):
        g = carve(masks[:2] + [np.zeros_like(masks[2])] + masks[3:], cams, BOUNDS, LEAF)
    assert len(g) == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(carve([m.astype(np.uint8) * 255 for m in masks], cams, BOUNDS, LEAF)) > 0


def _dino():
    from PIL import Image

    root = SHARED / DINO
    good = set((root / "dinoSR_good_silhouette_images.txt").read_text().split())
    cams, masks = [], []
    for line in (root / "dinoSR_par.txt").read_text().splitlines()[1:]:  # first line = view count
        f = line.split()
        if len(f) != 22 or f[0] not in good:
            continue
        vals = np.array(f[1:], dtype=np.float64)
        cams.append(Camera(f[0], vals[:9].reshape(3, 3), vals[9:18].reshape(3, 3), vals[18:], width=640,
                           height=480))
        sil = root / "silhouettes" / f[0].replace(".png", "_sil.png")
        masks.append(np.asarray(Image.open(sil)) > 127)
    return cams, masks


@requires_shared(DINO)
def test_middlebury_dino_real_carve():
    cams, masks = _dino()
    assert len(cams) == 15  # all but dinoSR0006
    bbox = (np.array([-0.061897, -0.018874, -0.057845]), np.array([0.010897, 0.068227, 0.015495]))
    leaf = float(np.max(bbox[1] - bbox[0])) / 60
    g = carve(masks, cams, bbox, leaf)
    n_total = np.prod(np.ceil((bbox[1] - bbox[0]) / leaf - 1e-9))
    frac = len(g) / n_total
    assert 0.15 < frac < 0.35, frac  # the dataset README reports ~24% for a 60^3 grid
    for cam, m in zip(cams, masks, strict=True):
        uv = cam.project(g.centres())
        col, row = np.floor(uv + 0.5).astype(int).T
        assert np.all((col >= 0) & (col < 640) & (row >= 0) & (row < 480)), cam.name
        assert np.all(m[row, col]), cam.name
    assert as_set(g) == as_set(carve_dense(masks, cams, bbox, leaf))


@pytest.mark.parametrize("distorted", [False, True])
def test_compiled_centre_test_equals_numpy(distorted):
    """carve_kernels.centres_in_mask after to_camera is carve._centres_inside point for point: behind the
    camera, off the image, next to pixel edges, with and without lens distortion."""
    from models.hull import _carve_kernels as carve_kernels
    from models.hull.carve import _centres_inside

    cam = default_rig()[0]
    if distorted:
        cam = Camera(cam.name, cam.K, cam.R, cam.t, [-0.25, 0.1, 0.002, -0.001, 0.0], cam.width, cam.height)
    rng = np.random.default_rng(0)
    mask = rng.random((cam.height, cam.width)) < 0.5
    pts = rng.uniform(-3, 3, (20000, 3)) + [0, 0, 1]
    pts[:5] = cam.center                                     # z == 0
    edge = np.stack([np.arange(100) - 0.5, np.arange(100) * 3.0 - 0.5], 1) + [200, 100]
    z = rng.uniform(1, 4, 100)
    ray = np.linalg.solve(cam.K, np.c_[edge, np.ones(100)].T).T * z[:, None]
    pts = np.r_[pts, (ray - cam.t) @ cam.R]                  # points on (or next to) pixel edges
    ref = _centres_inside(pts, cam, mask)
    got = carve_kernels.centres_in_mask(cam.to_camera(pts), cam.K, cam.dist, bool(np.any(cam.dist)), mask)
    assert 0 < ref.sum() < len(pts)
    np.testing.assert_array_equal(got, ref)


def test_compiled_carve_equals_numpy_with_distortion():
    cams = [Camera(c.name, c.K, c.R, c.t, [-0.25, 0.1, 0.002, -0.001, 0.0], c.width, c.height)
            for c in default_rig()]
    masks = [sphere_mask(c, (0.05, 0.0, 1.0), 0.35) for c in cams]
    a, b = carve(masks, cams, BOUNDS, LEAF), carve(masks, cams, BOUNDS, LEAF, reference=True)
    assert len(a) > 500
    np.testing.assert_array_equal(a.ijk, b.ijk)


def test_compiled_octree_levels_equal_numpy_on_uneven_bounds(monkeypatch):
    """The compiled level loop (``carve_kernels.octree_levels``) gives the numpy loop's hull where cubes stick out
    of bounds that are no power of two of leaves per axis (clipped edges, cubes dropped) and where whole
    cubes are full in every view (their leaves kept without a test), at two leaf sizes."""
    from models.hull import _carve_kernels as carve_kernels

    cams = default_rig()
    bounds = (np.array([-0.73, -0.41, 0.27]), np.array([0.58, 0.77, 1.71]))
    masks = [box_mask(c, (-0.3, -0.25, 0.5), (0.35, 0.3, 1.45)) for c in cams]
    seen = []
    levels = carve_kernels.octree_levels

    def spy(*args):
        out = levels(*args)
        seen.append(len(out[0]))
        return out

    monkeypatch.setattr(carve_kernels, "octree_levels", spy)
    monkeypatch.setenv("HULLFORGE_JIT", "1")  # the patch is on numba's module, not the build
    for leaf in (0.02, 0.013):
        a, b = carve(masks, cams, bounds, leaf), carve(masks, cams, bounds, leaf, reference=True)
        assert len(a) > 1000
        np.testing.assert_array_equal(a.ijk, b.ijk)
    assert len(seen) == 2 and min(seen) > 0  # full cubes met


def test_compiled_lex_sort_equals_voxelgrid_sorted():
    """carve_kernels.lex_sorted (three counting sorts) gives VoxelGrid.sorted's order, negative indices, ties
    on i and j, one cell and none included."""
    from models.hull import _carve_kernels as carve_kernels

    rng = np.random.default_rng(2)
    cells = np.unique(rng.integers(-40, 60, (5000, 3)), axis=0).astype(np.int32)
    for ijk in (cells[rng.permutation(len(cells))], cells[:1], cells[:0]):
        want = VoxelGrid(np.zeros(3), 0.01, ijk).sorted().ijk
        np.testing.assert_array_equal(carve_kernels.lex_sorted(np.ascontiguousarray(ijk)), want)
