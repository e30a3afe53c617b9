"""``hullforge train`` end to end: synthetic dataset -> artifacts (verified) + report; never trains on test."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from hullforge.cli import main
from models.store import artifacts
from tests.dataset_fixture import write_dataset
from training import reader

HAVE_SVM = True
try:
    import models.estimators.calibrated_svm  # noqa: F401
except ModuleNotFoundError:
    HAVE_SVM = False
MODELS = "rf,svm,rvm,linear" if HAVE_SVM else "rf,rvm,linear"


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    ds = write_dataset(root / "synthetic", frames_per_task=8, n_samples=60, noise=12.0)
    opened = []
    real_open = reader._open_shard

    def spy(dataset, task, split):
        opened.append((split, task["split"], task["key"]))
        return real_open(dataset, task, split)

    reader._open_shard = spy
    try:
        rc = main(["train", "--dataset", str(ds), "--models", MODELS, "--artifacts", str(root / "art"),
                   "--report", str(root / "report"), "--max-memory", "200MB",
                   "--rf-params", '{"n_estimators": 40}'])
    finally:
        reader._open_shard = real_open
    assert rc == 0
    return root, ds, opened


def test_artifacts_saved_and_verified(trained):
    root, ds, _ = trained
    manifest = reader.open_dataset(ds)
    for name in ["parts_rf", "orientation_rvm", "orientation_linear"] + (["parts_svm"] if HAVE_SVM else []):
        model, card = artifacts.load(name, root=root / "art")
        assert card["dataset"] == {"id": manifest.id, "checksum": manifest.manifest_sha256}
        assert card["metrics"]["test"] and card["metrics"]["val"]
        assert card["params"]
    rf, card = artifacts.load("parts_rf", root=root / "art")
    assert card["metrics"]["test"]["accuracy"] > 0.3  # 31 classes: chance is ~3 %
    assert rf.descriptor_config_.n_samples == 2000 and len(rf.part_names_) == 31
    ori, card = artifacts.load("orientation_rvm", root=root / "art")
    assert card["metrics"]["n_relevance_vectors"] > 0
    assert card["metrics"]["test"]["error_deg_z"] < 20


def test_tampered_artifact_is_refused(trained, tmp_path):
    root, _, _ = trained
    art = tmp_path / "art"
    shutil.copytree(root / "art", art)
    _, card = artifacts.load("parts_rf", root=art)
    f = art / "parts_rf" / card["version"] / card["model_file"]
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(artifacts.ArtifactIntegrityError):
        artifacts.load("parts_rf", root=art)


def test_never_trains_on_test(trained):
    root, ds, opened = trained
    m = json.loads((Path(ds) / "manifest.json").read_text())
    test_keys = {t["key"] for t in m["tasks"] if t["split"] == "test"}
    # every shard opened while reading a split belongs to that split; test shards only for scoring
    assert all(req == actual for req, actual, _ in opened)
    assert test_keys <= {k for req, _, k in opened if req == "test"}
    _, card = artifacts.load("parts_rf", root=root / "art")
    trained_on = set(card["extra"]["train_tasks"])
    assert trained_on and not trained_on & test_keys
    assert trained_on == {t["key"] for t in m["tasks"] if t["split"] == "train"}


def test_report_written(trained):
    root, _, _ = trained
    md = (root / "report" / "README.md").read_text()
    assert "55.05" in md and "Table 1" in md and "Orientation error" in md
    assert (root / "report" / "confusion_rf.png").stat().st_size > 1000
    assert list((root / "report").glob("orientation_*.png"))
    assert not [p for p in (root / "report").iterdir() if p.name.endswith(".tmp")]


def test_second_train_is_a_new_version(trained, capsys):
    root, ds, _ = trained
    assert main(["train", "--dataset", str(ds), "--models", "linear", "--artifacts", str(root / "art"),
                 "--report", str(root / "report2")]) == 0
    assert main(["models", "list", "--artifacts", str(root / "art")]) == 0
    out = capsys.readouterr().out
    assert "orientation_linear  v0002" in out and "test err X/Y/Z" in out and "test acc" in out


@pytest.mark.slow
def test_train_on_real_tiny_dataset(tmp_path):
    """Build the tiny configuration with the real generator and train every model on it."""
    pytest.importorskip("bpy")
    out = Path(os.environ.get("HULLFORGE_TINY_DATASET", "")) if os.environ.get("HULLFORGE_TINY_DATASET") else None
    if out is None or not (out / "manifest.json").exists():
        out = tmp_path / "tiny"
        assert main(["datasets", "build", "--config", "tiny", "--out", str(out), "--quiet"]) == 0
    rc = main(["train", "--dataset", str(out), "--models", MODELS, "--artifacts", str(tmp_path / "art"),
               "--report", str(tmp_path / "report"), "--rf-params", '{"n_estimators": 50}'])
    assert rc == 0
    _, card = artifacts.load("parts_rf", root=tmp_path / "art")
    assert card["metrics"]["test"]["accuracy"] > 1 / 31
    assert np.isfinite(card["metrics"]["test"]["accuracy"])
    assert (tmp_path / "report" / "README.md").exists()


def test_workers_and_background_rvm_do_not_change_the_models(trained, tmp_path):
    """Two processes for the shape contexts and the SVM's classes, and the RVM fitted alongside in its
    own process, give the same models as one process doing everything in turn."""
    _, ds, _ = trained
    common = ["train", "--dataset", str(ds), "--models", MODELS, "--max-memory", "200MB", "--voxels-per-frame", "20",
              "--rf-params", '{"n_estimators": 20}']
    for name, extra in (("one", ["--workers", "1", "--no-overlap"]), ("two", ["--workers", "2"])):
        assert main([*common, "--artifacts", str(tmp_path / name), "--report", str(tmp_path / f"rep_{name}"),
                     *extra]) == 0
    for model in ("parts_rf", "orientation_rvm", "orientation_linear") + (("parts_svm",) if HAVE_SVM else ()):
        (a, ca), (b, cb) = artifacts.load(model, root=tmp_path / "one"), artifacts.load(model, root=tmp_path / "two")
        for split in ("val", "test"):
            ma, mb = ca["metrics"][split], cb["metrics"][split]
            assert {k: v for k, v in ma.items() if "ms" not in k} == {k: v for k, v in mb.items() if "ms" not in k}
        x = np.linspace(0, 1, 3 * a.n_features_in_).reshape(3, -1)
        np.testing.assert_array_equal(a.predict(x), b.predict(x))
