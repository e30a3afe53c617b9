"""Reader: documented format, split enforcement, memory-budget subsampling, located errors."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from tests.dataset_fixture import write_dataset
from training.reader import DatasetError, iter_frames, load_split, open_dataset, parse_bytes


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("ds") / "synthetic", frames_per_task=6, n_samples=80)


def test_parse_bytes():
    assert parse_bytes("2GB") == 2_000_000_000
    assert parse_bytes("512MiB") == 512 * 2**20
    assert parse_bytes("1.5g") == 1_500_000_000
    assert parse_bytes(None) is None and parse_bytes(1234) == 1234
    with pytest.raises(ValueError, match="memory size"):
        parse_bytes("lots")


def test_iter_frames_shapes_and_points(dataset):
    recs = list(iter_frames(dataset, "train", ("orientation", "sequence", "shape_context", "label", "points",
                                               "index")))
    assert len(recs) == open_dataset(dataset).n_frames("train") == 24
    r = recs[0]
    assert r["orientation"].shape == (3,) and r["shape_context"].shape == (80, 1600)
    assert r["shape_context"].dtype == np.float16 and r["label"].shape == (80,)
    assert isinstance(r["sequence"], str)
    # points = origin + (ijk + 0.5) * voxel_size of the sampled rows
    ds = open_dataset(dataset)
    task = ds.tasks("train")[0]
    with h5py.File(ds.root / task["file"]) as h:
        off = h["frames/voxel_offset"][0]
        ijk = h["voxels/ijk"][off + h["samples/index"][0]]
        exp = h["frames/grid_origin"][0] + (ijk + 0.5) * h.attrs["voxel_size"]
        np.testing.assert_allclose(r["points"], exp, atol=1e-6)
        np.testing.assert_array_equal(r["label"], h["voxels/label"][off + h["samples/index"][0]])


def test_splits_are_disjoint_and_never_mixed(dataset):
    ds = open_dataset(dataset)
    tr = load_split(ds, "train", ("subject", "sequence", "label"))
    te = load_split(ds, "test", ("subject", "sequence", "label"))
    assert set(tr["subject"]) == {0, 1} and set(te["subject"]) == {3}
    assert not set(tr["sequence"]) & set(te["sequence"])
    assert not set(tr["task"]) & set(te["task"])


def test_refuses_shard_whose_split_disagrees(dataset, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(dataset, bad)
    m = json.loads((bad / "manifest.json").read_text())
    test_task = next(t for t in m["tasks"] if t["split"] == "test")
    train_task = next(t for t in m["tasks"] if t["split"] == "train")
    # point a train entry at a test shard: the shard's own 'split' attribute must stop it
    train_task["file"] = test_task["file"]
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match="refusing to mix splits"):
        load_split(bad, "train", ("label",))


def test_manifest_errors_name_file_and_field(dataset, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(dataset, bad)
    m = json.loads((bad / "manifest.json").read_text())
    m["tasks"][0]["split"] = "test"  # subject 0 is a train subject
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match=r"manifest.json: tasks\[0\].*subject 0 belongs to split 'train'"):
        open_dataset(bad)
    del m["tasks"][0]["n_frames"]
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match=r"tasks\[0\]\.n_frames"):
        open_dataset(bad)
    m["format"] = "other"
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match="'format'"):
        open_dataset(bad)
    with pytest.raises(FileNotFoundError, match="no manifest"):
        open_dataset(tmp_path / "nowhere")


def test_memory_budget_subsamples_reproducibly(dataset):
    full = load_split(dataset, "train", ("shape_context", "label"))
    assert full["voxels_per_frame"] == 80 and full["shape_context"].dtype == np.float32
    budget = 24 * 20 * (1600 * 4 + 1 + 8) + 24 * 4 * 64  # room for 20 voxels per frame
    a = load_split(dataset, "train", ("shape_context", "label"), max_memory=budget, rng=np.random.default_rng(3))
    b = load_split(dataset, "train", ("shape_context", "label"), max_memory=budget, rng=np.random.default_rng(3))
    c = load_split(dataset, "train", ("shape_context", "label"), max_memory=budget, rng=np.random.default_rng(4))
    assert a["voxels_per_frame"] == 20 and a["shape_context"].nbytes <= budget
    assert len(a["label"]) == 24 * 20
    np.testing.assert_array_equal(a["shape_context"], b["shape_context"])
    assert not np.array_equal(a["label"], c["label"])
    np.testing.assert_array_equal(np.bincount(a["frame_of_sample"]), np.full(24, 20))
    with pytest.raises(ValueError, match="cannot hold even one voxel"):
        load_split(dataset, "train", ("shape_context",), max_memory="10kB")
