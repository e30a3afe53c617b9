"""Training: the parts forest's feature set chosen by its parameters, recorded in the card with its widths."""

from __future__ import annotations

import inspect

import pytest

from models.descriptors.voxel_features import VoxelFeatureConfig
from models.errors import HullforgeError
from models.estimators.part_classifier import PartClassifier
from models.store import artifacts
from tests.dataset_fixture import write_dataset
from training.fit import part_features, train

GEODESIC = "shape_context+geodesic"
#: whether the classifier can carry the features' config to the runtime (models/estimators/part_classifier.py)
SUPPORTED = "voxel_features" in inspect.signature(PartClassifier.fit).parameters


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("ds") / "synthetic", frames_per_task=4, n_samples=40)


def test_feature_set_from_parameters():
    assert part_features(None, "rf") == ("shape_context", None, {})
    assert part_features({"n_estimators": 3}, "rf") == ("shape_context", None, {"n_estimators": 3})
    if SUPPORTED:
        name, cfg, rest = part_features({"features": GEODESIC, "voxel_features": {"repeat": 2}, "max_depth": 4},
                                        "rf")
        assert (name, cfg, rest) == (GEODESIC, VoxelFeatureConfig(repeat=2), {"max_depth": 4})
    for params, kind, field in [({"features": "depth"}, "rf", "'features'"),
                                ({"features": GEODESIC, "voxel_features": {"cells": 2}}, "rf", "'voxel_features'"),
                                ({"voxel_features": {}}, "rf", "'voxel_features'"),
                                ({"features": GEODESIC}, "svm", "'features'")]:
        with pytest.raises(HullforgeError, match=f"{kind}_params .*field {field}"):
            part_features(params, kind)


def test_card_records_the_baseline_inputs(dataset, tmp_path):
    out = train(dataset, ("rf",), artifacts=tmp_path, rf_params={"n_estimators": 3}, workers=1, overlap=False)
    _, card = artifacts.load("parts_rf", root=tmp_path)
    assert card["params"]["features"] == {"set": "shape_context", "widths": {"shape_context": 1600}}
    assert "n_estimators" in out["models"]["rf"]["params"]["rf_params_resolved"]


def test_geodesic_forest_is_trained_on_the_wide_rows_or_refused_in_one_line(dataset, tmp_path):
    params = {"n_estimators": 3, "features": GEODESIC}
    if not SUPPORTED:                 # refused before any data is read
        with pytest.raises(HullforgeError, match="PartClassifier.fit\\(X, y, voxel_features=...\\)"):
            part_features(params, "rf")
        with pytest.raises(HullforgeError, match="PartClassifier.fit\\(X, y, voxel_features=...\\)"):
            train(dataset, ("rf",), artifacts=tmp_path, rf_params=params, workers=1, overlap=False)
        assert not list(tmp_path.iterdir())
        return
    train(dataset, ("rf",), artifacts=tmp_path, rf_params=params, workers=1, overlap=False)
    model, card = artifacts.load("parts_rf", root=tmp_path)
    dim = VoxelFeatureConfig().dim
    assert card["params"]["features"]["widths"] == {"shape_context": 1600, "geodesic": dim}
    assert model.n_features_in_ == 1600 + dim
