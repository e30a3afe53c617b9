"""Shared fixtures: the asset cache and a small body model built once per test session."""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

from tests import shared_paths  # noqa: E402  -- resolves the shared folder (or tests/data) first


def pytest_report_header(config):
    src = "vendored tests/data" if shared_paths.USING_VENDORED else "shared folder"
    return f"hullforge shared data: {shared_paths.SHARED} ({src})"


@pytest.fixture(scope="session")
def mpfb2():
    from datagen.body import assets

    return assets.mpfb2_dir()


@pytest.fixture(scope="session")
def body_model_dir(tmp_path_factory, mpfb2):
    """A body model from 120 phenotypes (the default is 400): enough for 10 stable components."""
    from datagen.body.build import build_and_save

    root = tmp_path_factory.mktemp("artifacts")
    return build_and_save(out_root=root, n_population=120, seed=7, progress=False)


@pytest.fixture(scope="session")
def body_model(body_model_dir):
    from models.body.model import load_body_model

    return load_body_model(body_model_dir)


@pytest.fixture(scope="session")
def base_skeleton(mpfb2):
    """Rest bone heads and tails (31, 3) of the MakeHuman base mesh, lifted so its feet are on z = 0
    (floor-referenced, like every body-model skeleton)."""
    from datagen.body.makehuman import floor_base_body

    b = floor_base_body(mpfb2)
    return b.heads, b.tails


@dataclass(frozen=True)
class TinyTrained:
    artifacts: Path      # body_pca + parts_rf, parts_svm, orientation_rvm, orientation_linear
    dataset: Path        # the tiny Blender dataset (configs/tiny.toml)
    report: Path         # the training report


@pytest.fixture(scope="session")
def tiny_trained(tmp_path_factory, body_model_dir) -> TinyTrained:
    """The tiny Blender dataset and every model trained on it, built once per session for all the slow
    end-to-end tests. Read-only: a test that writes artifacts works on ``copy_artifacts`` of it."""
    pytest.importorskip("bpy", reason="the tiny dataset is rendered with Blender (pip bpy)")
    from hullforge.cli import main

    base = tmp_path_factory.mktemp("tiny_trained")
    root = base / "artifacts"
    shutil.copytree(Path(body_model_dir).parent, root / "body_pca")
    out = base / "tiny"
    assert main(["datasets", "build", "--config", "tiny", "--out", str(out), "--quiet"]) == 0
    assert main(["train", "--dataset", str(out), "--models", "rf,svm,rvm,linear", "--artifacts", str(root),
                 "--report", str(base / "train_report"), "--rf-params", '{"n_estimators": 30}']) == 0
    return TinyTrained(root, out, base / "train_report")


def copy_artifacts(trained: TinyTrained, dst: Path) -> Path:
    """A writable copy of the shared tiny artifacts root (evaluate --save-runtime and friends write)."""
    shutil.copytree(trained.artifacts, dst)
    return dst
