"""Names that become paths stay under their root (a dataset named "..")."""

from __future__ import annotations

import os

import pytest

from models.offline import shape_context_cache as sc_cache
from training.report import report_dir


def test_report_dir_stays_under_reports(tmp_path):
    base = tmp_path / "reports"
    base.mkdir()
    assert report_dir("tiny", base) == (base / "tiny").resolve()
    for bad in ("..", "../README.md", "a/b", ".git", ""):
        with pytest.raises(ValueError, match="report folder"):
            report_dir(bad, base)
    os.symlink(tmp_path, base / "escape")
    with pytest.raises(ValueError, match="outside"):
        report_dir("escape", base)


@pytest.mark.parametrize("name", ["..", "../x", "a/b", ".x"])
def test_build_refuses_an_unsafe_dataset_name_before_writing(tmp_path, monkeypatch, name):
    import dataclasses

    from datagen.dataset.build import build
    from datagen.dataset.config import load_config

    monkeypatch.chdir(tmp_path)
    config = dataclasses.replace(load_config("tiny"), name=name)
    for out in (None, tmp_path / "out"):
        with pytest.raises(ValueError, match="field 'name'"):
            build(config, out=out, progress=False)
    assert list(tmp_path.iterdir()) == []


def test_a_manifest_task_key_or_sha256_that_would_leave_the_dataset_is_refused(tmp_path):
    """``hullforge evaluate`` names its pictures after the task key (``pose_<key>.png``) and the shape-context
    cache after the sha256: a key of ``../../x`` wrote a PNG outside the report folder."""
    import json

    from models.offline import dataset_format as fmt
    from tests.dataset_fixture import write_dataset

    root = write_dataset(tmp_path / "ds", frames_per_task=2, n_samples=20, sc_dim=16, cyl_dim=8)
    man = json.loads((root / fmt.MANIFEST).read_text())
    fmt.validate_manifest(man, root / fmt.MANIFEST, root)
    for key in ("../../../outside", "a/b", "..", ".hidden"):
        bad = json.loads(json.dumps(man))
        bad["tasks"][3]["key"] = key
        with pytest.raises(fmt.DatasetError, match=r"manifest.json: tasks\[3\].key: shard key"):
            fmt.validate_manifest(bad, root / fmt.MANIFEST, root)
    task = dict(man["tasks"][0], sha256="../../" + "a" * 58)
    with pytest.raises(fmt.ShardError, match="has no sha256"):
        fmt.open_shard(root, task)


def test_dataset_show_replaces_a_planted_picture_link_instead_of_writing_through_it(tmp_path):
    import json

    from datagen.preview.dataset_view import show_frame
    from models.offline import dataset_format as fmt
    from tests.dataset_fixture import write_dataset

    root = write_dataset(tmp_path / "ds", frames_per_task=2, n_samples=20, sc_dim=16, cyl_dim=8)
    fmt.write_merged(root, json.loads((root / fmt.MANIFEST).read_text()))
    outside = tmp_path / "precious.txt"
    outside.write_text("keep me\n")
    os.symlink(outside, root / "show_frame0.png")
    out = show_frame(root, 0)
    assert outside.read_text() == "keep me\n"
    assert out == root / "show_frame0.png" and not out.is_symlink() and out.read_bytes()[:4] == b"\x89PNG"


def test_a_shape_context_cache_folder_linked_out_of_the_dataset_is_refused(tmp_path):
    import json

    from models.offline import dataset_format as fmt
    from tests.dataset_fixture import write_dataset

    root = write_dataset(tmp_path / "ds", frames_per_task=2, n_samples=20, stored_contexts=False)
    task = json.loads((root / fmt.MANIFEST).read_text())["tasks"][0]
    with fmt.open_shard(root, task) as h:
        a = sc_cache.shape_contexts(h, root, task)                   # written to <root>/.cache
        assert list((root / fmt.CACHE_DIR / "shape_context").iterdir())
        (tmp_path / "outside").mkdir()
        __import__("shutil").rmtree(root / fmt.CACHE_DIR)
        os.symlink(tmp_path / "outside", root / fmt.CACHE_DIR)
        with pytest.raises(fmt.DatasetError, match="shape-context cache: .* resolves outside"):
            sc_cache.shape_contexts(h, root, task)
        assert not list((tmp_path / "outside").iterdir())
        assert (sc_cache.shape_contexts(h, root, task, cache=False) == a).all()


def test_build_into_a_folder_of_ones_own_files_is_refused_before_replacing_any(tmp_path):
    """``--out`` at a non-empty folder that is not a dataset (no manifest): its rig.json was replaced."""
    from datagen.dataset.build import _refuse_foreign_files, build
    from datagen.dataset.config import load_config

    mine = tmp_path / "captures"
    mine.mkdir()
    (mine / "rig.json").write_text('{"my": "calibrated rig"}')
    with pytest.raises(ValueError, match=r"captures: not a dataset folder \(no manifest.json, no shards/\) and not "
                                         r"empty \(rig.json\)"):
        build(load_config("tiny"), out=mine, progress=False)
    assert (mine / "rig.json").read_text() == '{"my": "calibrated rig"}'
    assert sorted(p.name for p in mine.iterdir()) == ["rig.json"]        # no .lock left either
    killed = tmp_path / "killed"              # a build killed before its manifest, or one whose manifest was deleted
    (killed / "shards").mkdir(parents=True)
    for name in (".lock", "rig.json", "dataset.h5", ".manifest.json.x.tmp"):
        (killed / name).write_text("")
    _refuse_foreign_files(killed)
    _refuse_foreign_files(tmp_path / "killed" / "shards")      # empty
