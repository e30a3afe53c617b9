"""The format module's writer: deterministic bytes, layout checks, and version 2 (contexts computed on read)."""

from __future__ import annotations

import types

import h5py
import numpy as np
import pytest

from datagen.dataset.shards import shard_bytes
from models.descriptors.shape_context import DescriptorConfig, sample_voxels, shape_context
from models.offline import dataset_format as fmt
from models.offline import shape_context_cache as sc_cache

META = {"key": "s000_walk_f0000-0004", "subject": 0, "sequence": "walk", "split": "train", "seed": 7,
        "config_sha256": "a" * 64}


def _frames(n_frames=3, n_samples=120, seed=0):
    """Blob-shaped hulls whose stored contexts are computed the generator's way (float64 inputs)."""
    rng = np.random.default_rng(seed)
    cfg = DescriptorConfig(n_samples=n_samples)
    out = []
    for f in range(n_frames):
        ijk = np.unique(rng.normal(15, 5, (3000, 3)).round().clip(0, 40).astype(np.int16), axis=0)
        origin = np.array([-0.6123456789, -0.41234567, 0.0123456789]) + 0.01 * f
        centres = origin + (ijk + 0.5) * 0.03
        root = centres.mean(axis=0) + rng.normal(0, 0.01, 3)
        yaw = float(rng.uniform(-np.pi, np.pi))
        idx = sample_voxels(len(ijk), n_samples, rng)
        sc = shape_context(centres, idx, root, yaw, config=cfg)
        lab = rng.integers(0, 31, len(ijk)).astype(np.int8)
        out.append(types.SimpleNamespace(
            frame=f, shape=rng.normal(size=10), orientation=np.array([0.01, -0.02, yaw]), root=root,
            joints=rng.normal(size=(17, 3)), heads=rng.normal(size=(31, 3)), tails=rng.normal(size=(31, 3)),
            rotations=np.broadcast_to(np.eye(3), (31, 3, 3)), cylindrical=rng.random(400), grid_origin=origin,
            ijk=ijk, label=lab, sample_index=idx.astype(np.int32), sample_label=lab[idx],
            shape_context=sc.astype(np.float16), masks=None))
    return out, cfg


def test_same_frames_same_bytes_both_versions():
    frames, cfg = _frames()
    assert shard_bytes(frames, META, 0.03) == shard_bytes(frames, META, 0.03)
    v2 = shard_bytes(frames, META, 0.03, descriptors=cfg.to_dict())
    assert v2 == shard_bytes(frames, META, 0.03, descriptors=cfg.to_dict())
    assert len(v2) < 0.5 * len(shard_bytes(frames, META, 0.03))


def test_v2_recomputes_what_v1_stored():
    """Version 2 recomputes from the stored (float32) origin, root and yaw: the same votes except for
    the few a float32 rounding moves across a bin edge."""
    frames, cfg = _frames()
    with h5py.File(h5py.h5f.open_file_image(shard_bytes(frames, META, 0.03)), "r") as h1, \
            h5py.File(h5py.h5f.open_file_image(shard_bytes(frames, META, 0.03, descriptors=cfg.to_dict())),
                      "r") as h2:
        assert h1.attrs["format"] == fmt.SHARD_FORMAT_V1 and h2.attrs["format"] == fmt.SHARD_FORMAT
        a, b = sc_cache.shape_contexts(h1).astype(np.float64), sc_cache.shape_contexts(h2).astype(np.float64)
        assert fmt.sample_dims(h1) == fmt.sample_dims(h2) == (120, 1600)
    assert a.shape == b.shape == (3, 120, 1600)
    moved = np.abs(a - b).sum() / 2 / a.sum()  # fraction of the vote mass in another bin
    assert moved < 1e-3, moved


def test_writer_refuses_inconsistent_arrays():
    frames, cfg = _frames(2)
    bad = list(frames)
    bad[1] = types.SimpleNamespace(**{**vars(frames[1]), "sample_index": frames[1].sample_index + 10**6})
    with pytest.raises(fmt.DatasetError, match="samples/index"):
        shard_bytes(bad, META, 0.03)
    with pytest.raises(fmt.DatasetError, match="shard key"):
        shard_bytes(frames, {**META, "key": "../x"}, 0.03)


def _tiny_dataset(tmp_path):
    from tests.dataset_fixture import write_dataset

    root = write_dataset(tmp_path / "ds", frames_per_task=2, n_samples=20, sc_dim=16, cyl_dim=8)
    man = __import__("json").loads((root / fmt.MANIFEST).read_text())
    fmt.write_merged(root, man)
    return root, man


def test_a_shard_that_links_to_another_file_is_refused_even_with_its_sha256_in_the_manifest(tmp_path):
    """An external link would read a file outside the dataset (or zeros, if it is missing) past the sha256."""
    import hashlib

    root, man = _tiny_dataset(tmp_path)
    with h5py.File(tmp_path / "outside.h5", "w") as o:
        o["secret"] = np.arange(2, dtype=np.int32) + 1000
    task = man["tasks"][0]
    with h5py.File(root / task["file"], "a") as h:
        del h["frames/subject"]
        h["frames/subject"] = h5py.ExternalLink(str(tmp_path / "outside.h5"), "secret")
    data = (root / task["file"]).read_bytes()
    task.update(sha256=hashlib.sha256(data).hexdigest(), bytes=len(data))
    for verify in ("full", "fast", "fast"):
        with pytest.raises(fmt.ShardError, match=r"external link to .*outside\.h5"):
            fmt.open_shard(root, task, verify=verify)


def test_a_merged_view_of_a_missing_or_outside_file_is_refused_not_read_as_zeros(tmp_path):
    root, man = _tiny_dataset(tmp_path)
    with fmt.open_merged(root, man) as h:
        labels = h["voxels/label"][:]
    assert labels.any()
    with h5py.File(root / fmt.MERGED, "a") as h:
        shape, dtype = h["voxels/label"].shape, h["voxels/label"].dtype
        del h["voxels/label"]
        lay = h5py.VirtualLayout(shape=shape, dtype=dtype)
        lay[:] = h5py.VirtualSource(str(tmp_path / "nowhere.h5"), "voxels/label", shape=shape)
        h["voxels"].create_virtual_dataset("label", lay, fillvalue=0)
    with pytest.raises(fmt.DatasetError, match=r"dataset.h5: dataset 'voxels/label' views .*nowhere\.h5"):
        fmt.open_merged(root, man)
    with h5py.File(root / fmt.MERGED, "a") as h:       # a stored copy instead of the view: not the shards
        del h["voxels/label"]
        h["voxels"].create_dataset("label", data=np.zeros(shape, dtype))
    with pytest.raises(fmt.DatasetError, match="'voxels/label' is stored, not a view"):
        fmt.open_merged(root, man)


def test_rewriting_dataset_h5_never_writes_through_a_planted_temp_file_link(tmp_path):
    import os

    root, man = _tiny_dataset(tmp_path)
    outside = tmp_path / "precious.txt"
    outside.write_text("keep me\n")
    os.symlink(outside, root / f".{fmt.MERGED}.tmp")
    fmt.write_merged(root, man)
    assert outside.read_text() == "keep me\n" and not (root / fmt.MERGED).is_symlink()
    with fmt.open_merged(root, man) as h:
        assert h["frames/subject"].shape[0] == sum(t["n_frames"] for t in man["tasks"])


def _resigned(root, task, edit):
    """Edit a shard in place (h5py, mode 'a') and put its new sha256 and size in the task, as a forger with
    write access to the dataset would."""
    import hashlib

    with h5py.File(root / task["file"], "a") as h:
        edit(h)
    data = (root / task["file"]).read_bytes()
    task.update(sha256=hashlib.sha256(data).hexdigest(), bytes=len(data))
    return len(data)


@pytest.mark.parametrize("n_voxels", ["kept", "forged"])
def test_a_declared_billion_voxels_is_refused_before_any_read(tmp_path, n_voxels):
    """(10^9, 3) int16 voxels in a ~30 KB file: the unwritten chunks would read as 6 GB of zeros."""
    root, man = _tiny_dataset(tmp_path)
    task = man["tasks"][0]

    def edit(h):
        del h["voxels/ijk"]
        h.create_dataset("voxels/ijk", shape=(10**9, 3), dtype="int16", chunks=(65536, 3), compression="gzip")

    size = _resigned(root, task, edit)
    assert size < 100_000
    if n_voxels == "forged":
        task["n_voxels"] = 10**9
    expect = "manifest's n_voxels is" if n_voxels == "kept" else r"at most 16777216 per frame x 2 frames"
    with pytest.raises(fmt.ShardError, match=rf"{task['file']}: dataset 'voxels/ijk' declares 1000000000 rows, "
                                             rf".*{expect}"):
        fmt.open_shard(root, task)


def test_declared_shapes_must_be_stored_and_agree_with_the_manifest(tmp_path):
    root, man = _tiny_dataset(tmp_path)
    task = dict(man["tasks"][0])
    with fmt.open_shard(root, task) as h:                              # a valid shard passes
        n = h["voxels/ijk"].shape[0]
    assert n == task["n_voxels"]

    def unwritten(h):          # as many rows as the manifest says, but the chunks never written
        del h["voxels/label"]
        h.create_dataset("voxels/label", shape=(n,), dtype="int8", chunks=(max(n // 4, 1),), compression="gzip")

    t = dict(task)
    _resigned(root, t, unwritten)
    with pytest.raises(fmt.ShardError, match=r"dataset 'voxels/label' declares shape .* but stores 0 of its [45] "
                                             r"chunks"):
        fmt.open_shard(root, t)
    with pytest.raises(fmt.ShardError, match=r"manifest n_frames 0: expected an integer in \[1, 100000\]"):
        fmt.open_shard(root, {**t, "n_frames": 0})
    root2, man2 = _tiny_dataset(tmp_path / "b")
    t2 = dict(man2["tasks"][0])
    with pytest.raises(fmt.ShardError, match=r"dataset 'frames/subject' declares shape \(2,\), expected 3 rows "
                                             r"\(F, from the manifest's n_frames=3\)"):
        fmt.open_shard(root2, {**t2, "n_frames": 3})

    def lzf(h):
        data = h["voxels/label"][:]
        del h["voxels/label"]
        h.create_dataset("voxels/label", data=data, chunks=(len(data),), compression="lzf")

    _resigned(root2, t2, lzf)
    with pytest.raises(fmt.ShardError, match=r"dataset 'voxels/label' uses HDF5 filter\(s\) \[32000\]"):
        fmt.open_shard(root2, t2)


def test_a_manifest_linked_out_of_the_dataset_is_refused(tmp_path):
    from training.reader import DatasetError, open_dataset

    root, man = _tiny_dataset(tmp_path)
    (tmp_path / "elsewhere.json").write_text((root / fmt.MANIFEST).read_text())
    (root / fmt.MANIFEST).unlink()
    (root / fmt.MANIFEST).symlink_to(tmp_path / "elsewhere.json")
    with pytest.raises(DatasetError, match=r"manifest.json: a symbolic link out of the dataset folder"):
        open_dataset(root)
    from datagen.dataset.manifest import read_manifest

    with pytest.raises(DatasetError, match=r"manifest.json: a symbolic link out of the dataset folder"):
        read_manifest(root)                       # what dataset inspect and a resumed build read
    (root / fmt.MANIFEST).unlink()
    (root / "kept.json").write_text((tmp_path / "elsewhere.json").read_text())
    (root / fmt.MANIFEST).symlink_to("kept.json")                 # a link inside the folder is fine
    assert open_dataset(root).manifest == man
