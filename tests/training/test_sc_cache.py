"""Shape-context caches are derived data: a forged entry (its own digest recomputed) is never used, and
training on a dataset with forged, valid or no caches gives the same model."""

from __future__ import annotations

import hashlib
import shutil

import numpy as np
import pytest

from datagen.preview.dataset_view import inspect_dataset
from hullforge.cli import main
from models.offline import dataset_format as fmt
from models.offline import shape_context_cache as sc_cache
from tests.dataset_fixture import write_dataset
from training.reader import load_split, open_dataset

FIELDS = ("shape_context", "label")


@pytest.fixture(scope="module")
def dataset_v2(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("sc") / "synthetic", frames_per_task=3, n_samples=80,
                         stored_contexts=False)


def _fresh(dataset_v2, tmp_path, name="ds"):
    out = tmp_path / name
    shutil.copytree(dataset_v2, out, ignore=shutil.ignore_patterns(fmt.CACHE_DIR))
    fmt.write_merged(out, open_dataset(out).manifest)     # what `dataset inspect` reads after the checks
    return out


def _forge(path, shift=1):
    """What a forger with write access does: roll every frame's rows by one sample, rewrite the digest."""
    digest, payload, a, sel = sc_cache._read_cache(path, 1 << 30)
    sha = path.name.split("-")[0]
    task = {"sha256": sha}
    # the binding is public: the shard's sha256 and settings (read from the shard), the selection
    ds = open_dataset(path.parents[2])
    t = next(t for t in ds.manifest["tasks"] if t["sha256"] == sha)
    with ds.open_shard(t, t["split"]) as h:
        bind = sc_cache.cache_binding(task, h, sel)
    assert hashlib.sha256(bind + payload).digest() == digest   # the forger reproduces the binding
    sc_cache.write_cached_array(path, np.roll(a, shift, axis=1), bind, sel)
    return path


def _entries(ds_dir, rows: bool):
    got = sorted((ds_dir / fmt.CACHE_DIR / "shape_context").glob("*" + sc_cache.CACHE_SUFFIX))
    return [p for p in got if ("-rows-" in p.name) == rows]


def test_forged_full_cache_is_recomputed_and_reported(dataset_v2, tmp_path, caplog):
    ds_dir = _fresh(dataset_v2, tmp_path)
    ref = load_split(open_dataset(ds_dir, sc_cache=False), "train", FIELDS)
    load_split(ds_dir, "train", FIELDS)                       # writes the full caches
    entries = _entries(ds_dir, rows=False)
    assert len(entries) == len(open_dataset(ds_dir).tasks("train")) and not _entries(ds_dir, rows=True)
    assert inspect_dataset(ds_dir)["problems"] == []
    for p in entries:
        _forge(p)
    forged_bytes = {p: p.read_bytes() for p in entries}
    info = inspect_dataset(ds_dir)
    assert len(info["problems"]) == len(entries)
    assert all("differs from its recomputation" in line and str(ds_dir) in line for line in info["problems"])
    with caplog.at_level("WARNING"):
        got = load_split(ds_dir, "train", FIELDS)
    np.testing.assert_array_equal(got["shape_context"], ref["shape_context"])
    assert sum("differs from its recomputation" in r.getMessage() for r in caplog.records) == len(entries)
    # recomputed and rewritten: the next read and inspect are clean
    assert all(p.read_bytes() != forged_bytes[p] for p in entries)
    assert inspect_dataset(ds_dir)["problems"] == []


def test_forged_rows_cache_is_recomputed(dataset_v2, tmp_path):
    ds_dir = _fresh(dataset_v2, tmp_path)

    def kw():
        return {"voxels_per_frame": 17, "rng": np.random.default_rng(5)}

    ref = load_split(open_dataset(ds_dir, sc_cache=False), "train", FIELDS, **kw())
    load_split(ds_dir, "train", FIELDS, **kw())
    entries = _entries(ds_dir, rows=True)
    assert entries and not _entries(ds_dir, rows=False)
    for p in entries:
        _forge(p)
    assert len(inspect_dataset(ds_dir)["problems"]) == len(entries)
    got = load_split(ds_dir, "train", FIELDS, **kw())
    np.testing.assert_array_equal(got["shape_context"], ref["shape_context"])
    assert inspect_dataset(ds_dir)["problems"] == []


def test_cache_of_another_shard_is_not_used(dataset_v2, tmp_path):
    """An entry copied under another shard's name fails its binding (the shard's sha256 is inside)."""
    ds_dir = _fresh(dataset_v2, tmp_path)
    ref = load_split(open_dataset(ds_dir, sc_cache=False), "train", FIELDS)
    load_split(ds_dir, "train", FIELDS)
    a, b = _entries(ds_dir, rows=False)[:2]
    b.write_bytes(a.read_bytes())
    assert any("not of shard" in line for line in inspect_dataset(ds_dir)["problems"])
    np.testing.assert_array_equal(load_split(ds_dir, "train", FIELDS)["shape_context"], ref["shape_context"])


def test_one_forged_frame_is_caught_by_the_sampled_rows(dataset_v2, tmp_path):
    """Every frame has rows checked, so a forgery confined to one frame's rows is still found."""
    ds_dir = _fresh(dataset_v2, tmp_path)
    load_split(ds_dir, "train", FIELDS)
    p = _entries(ds_dir, rows=False)[0]
    digest, payload, a, sel = sc_cache._read_cache(p, 1 << 30)
    ds = open_dataset(ds_dir)
    t = next(t for t in ds.manifest["tasks"] if t["sha256"] == p.name.split("-")[0])
    with ds.open_shard(t, t["split"]) as h:
        assert sc_cache.check_cached_rows(h, a) is None
        forged = a.copy()
        forged[2] = np.roll(forged[2], 1, axis=0)
        assert sc_cache.check_cached_rows(h, forged).startswith("frame 2 row ")


def _train(ds_dir, art):
    rc = main(["train", "--dataset", str(ds_dir), "--models", "rf", "--artifacts", str(art),
               "--report", str(art.parent / (art.name + "-report")), "--max-memory", "200MB", "--workers", "1",
               "--rf-params", '{"n_estimators": 8}', "--no-overlap"])
    assert rc == 0
    from models.store import artifacts

    _, card = artifacts.load("parts_rf", root=art)
    return card["sha256"], card["metrics"]["test"]["accuracy"]


def test_training_gives_the_same_model_with_forged_valid_or_no_caches(tmp_path):
    ds_dir = write_dataset(tmp_path / "ds", frames_per_task=4, n_samples=60, noise=12.0, stored_contexts=False)
    cold = _train(ds_dir, tmp_path / "cold")             # no cache yet: computes and writes them
    entries = sorted((ds_dir / fmt.CACHE_DIR / "shape_context").glob("*" + sc_cache.CACHE_SUFFIX))
    assert entries
    warm = _train(ds_dir, tmp_path / "warm")             # valid caches
    for p in entries:
        _forge(p)
    forged = _train(ds_dir, tmp_path / "forged")         # forged caches: recomputed
    shutil.rmtree(ds_dir / fmt.CACHE_DIR)
    open_dataset(ds_dir)
    assert cold == warm == forged
