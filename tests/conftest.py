"""Shared fixtures: the asset cache and a small body model built once per test session."""

from __future__ import annotations

import os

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
