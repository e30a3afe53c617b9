"""Reader: documented format, split enforcement, memory-budget subsampling, located errors."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from models.offline import shape_context_cache as sc_cache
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
    # a train entry whose (checksummed) shard is a test shard: the shard's own 'split' attribute stops it
    shutil.copyfile(bad / test_task["file"], bad / train_task["file"])
    train_task.update(sha256=test_task["sha256"], bytes=test_task["bytes"])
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


# ------------------------------------------------------------------------------------- integrity
def _copy(dataset, tmp_path, name="bad"):
    import shutil

    out = tmp_path / name
    shutil.copytree(dataset, out)
    return out, json.loads((out / "manifest.json").read_text())


def _train_shard(m) -> str:
    return next(t for t in m["tasks"] if t["split"] == "train")["file"]


def test_deleted_shard_is_an_error_naming_it(dataset, tmp_path):
    bad, m = _copy(dataset, tmp_path)
    (bad / _train_shard(m)).unlink()
    with pytest.raises(DatasetError, match=rf"{_train_shard(m)}: missing"):
        open_dataset(bad)


def test_truncated_shard_is_a_clean_error_naming_it(dataset, tmp_path):
    bad, m = _copy(dataset, tmp_path)
    p = bad / _train_shard(m)
    p.write_bytes(p.read_bytes()[:1000])
    with pytest.raises(DatasetError, match=rf"{_train_shard(m)}: 1000 bytes, the manifest says \d+"):
        load_split(bad, "train", ("label",))
    # without a size in the manifest the hash still refuses it, and never as a raw OSError
    for t in m["tasks"]:
        t.pop("bytes")
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match=rf"{_train_shard(m)}: sha256 .* differs"):
        load_split(bad, "train", ("label",))


@pytest.mark.parametrize("mode", ["full", "fast"])
def test_every_flipped_byte_is_refused(dataset, tmp_path, mode):
    """Flip one byte at offsets spread over the whole file (superblock, headers, gzip chunks, raw data):
    the reader refuses every one, in both modes (the flip changes the file's times, so fast mode re-hashes)."""
    bad, m = _copy(dataset, tmp_path)
    p = bad / _train_shard(m)
    orig = p.read_bytes()
    ds = open_dataset(bad, verify=mode)
    ds.verify_all("train")  # in fast mode this writes the record the flips must not fool
    offsets = sorted({0, 8, 100, 1000, len(orig) // 3, len(orig) // 2, 2 * len(orig) // 3, len(orig) - 1}
                     | set(np.random.default_rng(1).integers(0, len(orig), 12).tolist()))
    for off in offsets:
        data = bytearray(orig)
        data[off] ^= 0x5A
        p.write_bytes(bytes(data))
        with pytest.raises(DatasetError, match=rf"{_train_shard(m)}: sha256"):
            load_split(ds, "train", ("shape_context", "label", "orientation"))
    p.write_bytes(orig)
    assert len(load_split(ds, "train", ("label",))["label"]) == 24 * 80


def test_fast_mode_skips_hashing_only_for_a_matching_old_record(dataset, tmp_path, monkeypatch):
    import os

    from models.offline import dataset_format as fmt
    good, m = _copy(dataset, tmp_path, "good")
    ds = open_dataset(good, verify="fast")
    ds.verify_all()
    recs = json.loads((good / fmt.VERIFIED).read_text())
    assert set(recs) == {t["file"] for t in m["tasks"]}
    hashed = []
    real = fmt.hashlib.sha256
    monkeypatch.setattr(fmt.hashlib, "sha256", lambda data=b"": hashed.append(len(data)) or real(data))
    ds.verify_all()
    assert len(hashed) == len(m["tasks"])  # records younger than the file times are not trusted (racy)
    for t in m["tasks"]:  # age the files: now the records vouch
        os.utime(good / t["file"], ns=(1, 1))
    hashed.clear()
    ds.verify_all()
    assert len(hashed) == len(m["tasks"])  # utime changed mtime and ctime: hashed once more, re-recorded
    rec = json.loads((good / fmt.VERIFIED).read_text())
    for r in rec.values():
        r["verified_ns"] += int(10e9)  # as if verified 10 s after the last change
    (good / fmt.VERIFIED).write_text(json.dumps(rec))
    hashed.clear()
    ds.verify_all()
    assert hashed == []
    # a same-size change behind the record's back changes ctime: caught
    p = good / _train_shard(m)
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 1
    p.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="sha256"):
        ds.verify_all("train")


def test_unbuilt_task_is_an_error(dataset, tmp_path):
    bad, m = _copy(dataset, tmp_path)
    next(t for t in m["tasks"] if t["split"] == "train")["sha256"] = None
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match="no sha256 in the manifest"):
        load_split(bad, "train", ("label",))


# ------------------------------------------------------------------------------------- paths
@pytest.mark.parametrize("name", ["..", "../x", "a/b", ".hidden", ""])
def test_unsafe_dataset_name_is_refused(dataset, tmp_path, name):
    bad, m = _copy(dataset, tmp_path)
    m["name"] = name
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match="field 'name'"):
        open_dataset(bad)


@pytest.mark.parametrize("file", ["../outside.h5", "/etc/passwd", "shards/../../x.h5", "other/x.h5",
                                  "shards/x.txt", "shards/.x.h5"])
def test_shard_file_outside_the_folder_is_refused(dataset, tmp_path, file):
    bad, m = _copy(dataset, tmp_path)
    m["tasks"][0]["file"] = file
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match=r"tasks\[0\]\.file"):
        open_dataset(bad)


def test_shard_symlinked_out_of_the_folder_is_refused(dataset, tmp_path):
    import os

    bad, m = _copy(dataset, tmp_path)
    p = bad / _train_shard(m)
    outside = tmp_path / "outside.h5"
    p.rename(outside)
    os.symlink(outside, p)
    with pytest.raises(DatasetError, match="outside"):
        open_dataset(bad)


def test_pose_eval_frames_go_through_the_reader_checks(dataset, tmp_path):
    import shutil

    from training.pose_eval import iter_frames as pose_frames

    frames = list(pose_frames(open_dataset(dataset), "test", with_shape_context=True))
    assert len(frames) == open_dataset(dataset).n_frames("test") == 6
    f = frames[0]
    assert f["shape_context"].shape == (80, 1600) and f["sample_index"].shape == (80,)
    assert len(f["hull"].centres()) > 80 and f["subject"] == 3
    bad, m = _copy(dataset, tmp_path)
    test_task = next(t for t in m["tasks"] if t["split"] == "test")
    train_task = next(t for t in m["tasks"] if t["split"] == "train")
    shutil.copyfile(bad / train_task["file"], bad / test_task["file"])  # a train shard in the test split
    test_task.update(sha256=train_task["sha256"], bytes=train_task["bytes"])
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match="refusing to mix splits"):
        list(pose_frames(open_dataset(bad), "test"))
    p = bad / test_task["file"]
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="sha256"):
        list(pose_frames(open_dataset(bad), "test"))


# ------------------------------------------------------------------------------------- version 2
@pytest.fixture(scope="module")
def dataset_v2(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("ds2") / "synthetic", frames_per_task=3, n_samples=80,
                         stored_contexts=False)


def test_v2_contexts_are_computed_from_the_voxels_and_cached(dataset_v2, monkeypatch):
    from models.descriptors.shape_context import shape_context
    from models.offline import dataset_format as fmt

    ds = open_dataset(dataset_v2)
    task = ds.tasks("train")[0]
    with ds.open_shard(task, "train") as h:
        assert h.attrs["format"] == fmt.SHARD_FORMAT and "samples/shape_context" not in h
        f = fmt.read_frame(h, 1)
    expect = shape_context(f["centres"], f["sample_index"].astype(np.int64), f["root"].astype(np.float64),
                           float(f["orientation"][2])).astype(np.float16)
    recs = list(iter_frames(ds, "train", ("shape_context", "label")))
    np.testing.assert_array_equal(recs[1]["shape_context"], expect)
    assert recs[1]["shape_context"].shape == (80, 1600)
    np.testing.assert_allclose(recs[1]["shape_context"].astype(np.float64).sum(axis=1), 1.0, atol=1e-2)
    cached = sorted((dataset_v2 / fmt.CACHE_DIR / "shape_context").glob("*" + sc_cache.CACHE_SUFFIX))
    assert len(cached) == len(ds.tasks("train")) and cached[0].name.split("-")[0] in {
        t["sha256"] for t in ds.tasks("train")}
    calls = []
    real = sc_cache.compute_shape_contexts
    monkeypatch.setattr(sc_cache, "compute_shape_contexts", lambda h: calls.append(h.filename) or real(h))
    a = load_split(ds, "train", ("shape_context", "label"))
    assert calls == []  # all from the cache
    # a damaged cache entry is recomputed, never used
    blob = bytearray(cached[0].read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    cached[0].write_bytes(bytes(blob))
    b = load_split(ds, "train", ("shape_context", "label"))
    assert len(calls) == 1
    np.testing.assert_array_equal(a["shape_context"], b["shape_context"])
    c = load_split(open_dataset(dataset_v2, sc_cache=False), "train", ("shape_context", "label"))
    np.testing.assert_array_equal(a["shape_context"], c["shape_context"])


def test_v2_shard_is_verified_like_v1(dataset_v2, tmp_path):
    bad, m = _copy(dataset_v2, tmp_path)
    p = bad / _train_shard(m)
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0x01
    p.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="sha256"):
        load_split(bad, "train", ("shape_context",))


def test_v2_selected_rows_equal_the_full_contexts_and_are_cached(dataset_v2, tmp_path, monkeypatch):
    """Only the kept voxels' rows are computed (in 2 worker processes): the same float16 values as the
    full computation, cached per selection, and the full cache is preferred once it exists."""
    import shutil

    from models.offline import dataset_format as fmt

    ds_dir = tmp_path / "ds"
    shutil.copytree(dataset_v2, ds_dir, ignore=shutil.ignore_patterns(fmt.CACHE_DIR))
    calls = []
    real = sc_cache.compute_shape_contexts
    monkeypatch.setattr(sc_cache, "compute_shape_contexts", lambda h: calls.append(h.filename) or real(h))
    fields = ("shape_context", "label")

    def kw(seed=5):
        return {"voxels_per_frame": 17, "rng": np.random.default_rng(seed)}

    full = load_split(open_dataset(ds_dir, sc_cache=False), "train", fields, sc_rows=False, **kw())
    assert len(calls) == len(open_dataset(ds_dir).tasks("train"))
    calls.clear()
    a = load_split(ds_dir, "train", fields, workers=2, **kw())
    assert calls == [] and a["voxels_per_frame"] == 17
    np.testing.assert_array_equal(a["shape_context"], full["shape_context"])
    np.testing.assert_array_equal(a["label"], full["label"])
    cached = sorted((ds_dir / fmt.CACHE_DIR / "shape_context").glob("*-rows-*" + sc_cache.CACHE_SUFFIX))
    assert len(cached) == len(open_dataset(ds_dir).tasks("train"))
    monkeypatch.setattr("training.reader._frame_rows", lambda job: pytest.fail("recomputed"))
    b = load_split(ds_dir, "train", fields, **kw())   # from the rows cache
    np.testing.assert_array_equal(b["shape_context"], full["shape_context"])
    load_split(ds_dir, "train", fields)             # every row: the full cache is written ...
    c = load_split(ds_dir, "train", fields, **kw(6))  # ... and then used
    assert len(calls) == len(open_dataset(ds_dir).tasks("train"))
    assert c["shape_context"].shape == (len(c["label"]), 1600)


def test_shape_context_rows_match_every_row_with_duplicates_and_spill_check():
    from models.descriptors.shape_context import DescriptorConfig, shape_context
    from training.reader import _frame_rows as frame_rows

    rng = np.random.default_rng(2)
    pts = np.round(rng.normal(size=(3000, 3)) * [0.2, 0.2, 0.5] / 0.02) * 0.02  # a grid: ties on bin edges
    idx = np.sort(rng.choice(3000, 400, replace=False))
    idx[7] = idx[6]  # a duplicate sample votes at r = 0
    root, yaw = np.array([0.01, -0.02, 0.1]), 0.7
    cfg = DescriptorConfig()
    expect = shape_context(pts, idx, root, yaw, config=cfg, reference=True).astype(np.float16)
    rows = np.unique(np.r_[rng.choice(400, 60, replace=False), 0, 6, 7, 399])
    np.testing.assert_array_equal(frame_rows((pts[idx], rows, root, yaw, cfg)), expect[rows])
    np.testing.assert_array_equal(frame_rows((pts[idx], np.arange(400), root, yaw, cfg)), expect)
