"""The fast paths of one dataset frame: cropped silhouette jitter, pyrender frames without Blender."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from datagen.frame.noise import NoiseConfig, _jitter, _jitter_reference, apply_noise
from tests import shared_paths

REPO = shared_paths.REPO


def _blob_mask(shape, centre, radii):
    r, c = np.mgrid[: shape[0], : shape[1]]
    return ((r - centre[0]) / radii[0]) ** 2 + ((c - centre[1]) / radii[1]) ** 2 <= 1


@pytest.mark.parametrize("centre", [(120, 160), (3, 5), (236, 318)])  # middle, touching two corners
def test_cropped_jitter_equals_whole_image(centre):
    from scipy import ndimage

    rng = np.random.default_rng(1)
    m = _blob_mask((240, 320), centre, (40, 25)) | _blob_mask((240, 320), (centre[0], centre[1] // 2), (6, 30))
    for amp in (0.7, 3.0, 9.0):
        field = ndimage.gaussian_filter(rng.standard_normal(m.shape), 3.0)
        field *= amp / field.std()
        ref = _jitter_reference(m, field)
        assert ref.sum() != m.sum()  # the field does move the boundary
        assert np.array_equal(_jitter(m, field), ref)


@pytest.mark.parametrize("centre", [(120, 160), (0, 0), (239, 319), (120, 0)])  # middle, corners, an edge
def test_boxed_pixel_scans_equal_whole_image(centre):
    from scipy import ndimage

    from datagen.frame.noise import _argwhere_boxed, _edge_pixels

    m = _blob_mask((240, 320), centre, (30, 12)) | _blob_mask((240, 320), (centre[0], 300), (3, 3))
    assert np.array_equal(_argwhere_boxed(m), np.argwhere(m))
    assert np.array_equal(_edge_pixels(m), np.argwhere(m & ~ndimage.binary_erosion(m)))
    empty = np.zeros((20, 30), bool)
    assert _argwhere_boxed(empty).shape == _edge_pixels(empty).shape == (0, 2)


@pytest.mark.parametrize("shape", [(240, 320), (768, 1024), (13, 9), (40, 25), (5, 60)])
def test_compiled_smoothing_equals_scipy_bit_for_bit(shape):
    """The jitter field's compiled Gaussian gives scipy's numbers exactly (so its std and every threshold
    after it are unchanged), C-ordered; kernels as wide as the image fall back to scipy."""
    from scipy import ndimage

    from datagen.frame.noise import _smooth

    x = np.random.default_rng(shape[0]).standard_normal(shape)
    for sigma in (0.7, 3.0, 4.0, 9.0):
        got, want = _smooth(x, sigma), ndimage.gaussian_filter(x, sigma, mode="reflect")
        assert got.flags.c_contiguous and got.dtype == np.float64
        assert np.array_equal(got, want), (shape, sigma, np.abs(got - want).max())
        assert got.std() == want.std()


def test_jitter_field_draws_and_numbers_equal_scipy():
    """The compiled field (drawn into and filtered in kept scratch images) is scipy's filter of the same
    draws, leaves the rng where the whole-image draw leaves it, and follows image size changes."""
    from scipy import ndimage

    from datagen.frame.noise import _jitter_field

    for shape, sigma in [((240, 320), 3.0), ((120, 160), 3.0), ((240, 320), 4.0), ((9, 40), 3.0)]:
        a, b = np.random.default_rng(11), np.random.default_rng(11)
        got = _jitter_field(a, shape, sigma).copy()
        want = ndimage.gaussian_filter(b.standard_normal(shape), sigma, mode="reflect")
        assert np.array_equal(got, want) and got.std() == want.std()
        assert a.integers(1 << 62) == b.integers(1 << 62)
        assert np.array_equal(_jitter_field(np.random.default_rng(11), shape, sigma, reference=True), want)


def test_noise_fast_path_equals_reference():
    """Every effect at once, many seeds and places: the cropped paths draw the same numbers from the rng
    and give the same masks as the whole-image reference."""
    cfg = NoiseConfig(jitter_px=1.0, jitter_scale_px=3.0, holes=3, hole_radius_px=(1.0, 3.0), blobs=3,
                      blob_radius_px=(1.0, 4.0))
    for seed, centre in enumerate([(120, 160), (2, 3), (237, 316), (60, 318)] * 3):
        m = _blob_mask((240, 320), centre, (50, 15))
        a_rng, b_rng = np.random.default_rng(seed), np.random.default_rng(seed)
        a, b = apply_noise(m, cfg, a_rng), apply_noise(m, cfg, b_rng, reference=True)
        assert np.array_equal(a, b) and not np.array_equal(a, m)
        assert a_rng.integers(1 << 62) == b_rng.integers(1 << 62)


def test_noise_zero_field_is_identity_and_seeded():
    m = _blob_mask((60, 80), (30, 40), (20, 10))
    assert np.array_equal(_jitter(m, np.zeros(m.shape)), m)
    cfg = NoiseConfig(jitter_px=1.0, holes=2, blobs=2)
    a = apply_noise(m, cfg, np.random.default_rng(5))
    b = apply_noise(m, cfg, np.random.default_rng(5))
    assert np.array_equal(a, b) and not np.array_equal(a, m)


_SCRIPT = """
import json, sys
import numpy as np
from datagen.dataset.config import NoiseConfig, CarveConfig
from datagen.frame.pipeline import SubjectScene, process_frame
from models.body.model import load_body_model
from models.offline.camera_rigs import default_rig
from models.descriptors.shape_context import DescriptorConfig
body = load_body_model(sys.argv[1])
scene = SubjectScene(body, np.zeros(body.n_components), default_rig(160, 120, f=140.0), "pyrender")
rot = np.tile(np.eye(3), (31, 1, 1))
fr = process_frame(scene, 0, rot, scene.rest_heads[0], np.random.default_rng(0), NoiseConfig(),
                   CarveConfig(), DescriptorConfig(n_samples=200))
scene.close()
print(json.dumps({"bpy": "bpy" in sys.modules, "voxels": int(len(fr.ijk)), "sc": list(fr.shape_context.shape)}))
"""


def test_pyrender_frame_does_not_import_bpy(body_model_dir):
    pytest.importorskip("pyrender")
    env = dict(os.environ, PYTHONPATH=str(REPO), PYOPENGL_PLATFORM="osmesa")
    out = subprocess.run([sys.executable, "-c", _SCRIPT, str(body_model_dir)], env=env, capture_output=True,
                         text=True, timeout=300, cwd=REPO)
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["bpy"] is False
    assert res["voxels"] > 1000
    assert res["sc"] == [200, 1600]
