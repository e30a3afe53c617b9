"""Reader: the part inputs [shape context | geodesic features] built in place from each frame's stored hull."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from models.descriptors.voxel_features import VoxelFeatureConfig, part_inputs, voxel_features
from tests.dataset_fixture import write_dataset
from training.reader import iter_frames, load_split, open_dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("ds") / "synthetic", frames_per_task=4, n_samples=60)


def test_voxel_features_field_is_the_whole_hulls_features_at_the_samples(dataset):
    cfg = VoxelFeatureConfig(cell=1, n_extremities=3)
    rec = next(iter(iter_frames(dataset, "train", ("voxel_features", "index"), voxel_features=cfg)))
    ds = open_dataset(dataset)
    with h5py.File(ds.root / ds.tasks("train")[0]["file"]) as h:
        off = h["frames/voxel_offset"][:2]
        hull = h["voxels/ijk"][off[0]:off[1]]
        want = voxel_features(hull, float(h.attrs["voxel_size"]), h["samples/index"][0], cfg)
    assert rec["voxel_features"].shape == (60, cfg.n_features)
    np.testing.assert_array_equal(rec["voxel_features"], want)


def test_part_inputs_keep_the_same_voxels_and_equal_the_runtime_assembly(dataset):
    cfg = VoxelFeatureConfig()
    plain = load_split(dataset, "train", ("shape_context", "label", "index"), rng=np.random.default_rng(1),
                       voxels_per_frame=25)
    wide = load_split(dataset, "train", ("shape_context", "label", "index"), rng=np.random.default_rng(1),
                      voxels_per_frame=25, part_features=cfg)
    assert "shape_context" not in wide and wide["part_inputs"].shape == (len(plain["label"]), 1600 + cfg.dim)
    np.testing.assert_array_equal(wide["label"], plain["label"])
    np.testing.assert_array_equal(wide["part_inputs"][:, :1600], plain["shape_context"])
    # frame 0 as the runtime would assemble it: its contexts, then the features of its hull at its rows
    ds = open_dataset(dataset)
    with h5py.File(ds.root / ds.tasks("train")[0]["file"]) as h:
        off = h["frames/voxel_offset"][:2]
        hull, vs = h["voxels/ijk"][off[0]:off[1]], float(h.attrs["voxel_size"])
    rows = wide["frame_of_sample"] == 0
    np.testing.assert_array_equal(wide["part_inputs"][rows],
                                  part_inputs(plain["shape_context"][rows], hull, vs, plain["index"][rows], cfg))


def test_memory_budget_counts_the_appended_columns(dataset):
    cfg = VoxelFeatureConfig()
    F = open_dataset(dataset).n_frames("train")
    per = (1600 + cfg.dim) * 4 + 1 + 8 + 4 * cfg.n_features
    budget = F * 30 * per + F * 4 * 64                      # room for 30 voxels per frame of the wide rows
    wide = load_split(dataset, "train", ("shape_context", "label"), max_memory=budget, part_features=cfg)
    assert wide["voxels_per_frame"] == 30
    assert wide["part_inputs"].nbytes + wide["voxel_features"].nbytes <= budget
    plain = load_split(dataset, "train", ("shape_context", "label"), max_memory=budget)
    assert plain["voxels_per_frame"] == 31                  # the narrower rows fit one more voxel per frame
