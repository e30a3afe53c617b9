"""Training: the parts forest's feature set chosen by its parameters (the geodesic set by default, the SVMs'
shape contexts only), recorded in the card with its widths, and carried to the runtime."""

from __future__ import annotations

import numpy as np
import pytest

from models.descriptors.voxel_features import VoxelFeatureConfig, feature_config_of
from models.errors import HullforgeError
from models.store import artifacts
from tests.dataset_fixture import write_dataset
from training.fit import part_features, train

GEODESIC = "shape_context+geodesic"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("ds") / "synthetic", frames_per_task=4, n_samples=40)


def test_feature_set_from_parameters():
    assert part_features(None, "rf") == (GEODESIC, VoxelFeatureConfig(), {})
    assert part_features(None, "svm") == ("shape_context", None, {})
    assert part_features({"features": "shape_context", "n_estimators": 3}, "rf") == \
        ("shape_context", None, {"n_estimators": 3})
    name, cfg, rest = part_features({"features": GEODESIC, "voxel_features": {"repeat": 2}, "max_depth": 4}, "rf")
    assert (name, cfg, rest) == (GEODESIC, VoxelFeatureConfig(repeat=2), {"max_depth": 4})
    for params, kind, field in [({"features": "depth"}, "rf", "'features'"),
                                ({"features": GEODESIC, "voxel_features": {"cells": 2}}, "rf", "'voxel_features'"),
                                ({"features": "shape_context", "voxel_features": {}}, "rf", "'voxel_features'"),
                                ({"features": GEODESIC}, "svm", "'features'")]:
        with pytest.raises(HullforgeError, match=f"{kind}_params .*field {field}"):
            part_features(params, kind)


def test_card_records_the_baseline_inputs(dataset, tmp_path):
    out = train(dataset, ("rf",), artifacts=tmp_path, rf_params={"n_estimators": 3, "features": "shape_context"},
                workers=1, overlap=False)
    model, card = artifacts.load("parts_rf", root=tmp_path)
    assert card["params"]["features"] == {"set": "shape_context", "widths": {"shape_context": 1600}}
    assert "n_estimators" in out["models"]["rf"]["params"]["rf_params_resolved"]
    assert feature_config_of(model) is None and model.n_features_in_ == 1600


def test_the_default_forest_is_trained_on_the_wide_rows_and_carries_their_config(dataset, tmp_path):
    train(dataset, ("rf",), artifacts=tmp_path, rf_params={"n_estimators": 3}, workers=1, overlap=False)
    dim = VoxelFeatureConfig().dim
    for runtime in (False, True):
        model, card = artifacts.load("parts_rf", root=tmp_path, runtime=runtime)
        assert card["params"]["features"]["widths"] == {"shape_context": 1600, "geodesic": dim}
        assert feature_config_of(model) == VoxelFeatureConfig()
        assert model.predict_proba(np.zeros((2, 1600 + dim), np.float32)).shape == (2, 31)


def test_the_forest_has_a_context_stage_unless_turned_off(dataset, tmp_path):
    from models.descriptors.part_context import ContextConfig
    from training.fit import context_setting

    out = train(dataset, ("rf",), artifacts=tmp_path / "a", rf_params={"n_estimators": 3}, workers=1, overlap=False)
    model, card = artifacts.load("parts_rf", root=tmp_path / "a", runtime=True)
    assert model.has_context and card["params"]["context"] == ContextConfig().to_dict()
    scores = out["models"]["rf"]["metrics"]["context"]
    assert set(scores) == {"val", "test"}
    assert all(0 <= scores[s][k]["accuracy"] <= 1 for s in scores for k in ("first", "context"))
    train(dataset, ("rf",), artifacts=tmp_path / "b", rf_params={"n_estimators": 3, "context": False}, workers=1,
          overlap=False)
    model, card = artifacts.load("parts_rf", root=tmp_path / "b", runtime=True)
    assert not model.has_context and card["params"]["context"] is None
    assert context_setting({"context": {"boxes": [0.1]}, "max_depth": 3}, VoxelFeatureConfig()) == \
        (ContextConfig(boxes=(0.1,)), {"max_depth": 3})
    for given in ({"cells": 1}, "yes"):
        with pytest.raises(HullforgeError, match="field 'context'"):
            context_setting({"context": given}, VoxelFeatureConfig())
    with pytest.raises(HullforgeError, match="shape contexts alone"):
        context_setting({"context": {"boxes": [0.1]}}, None)
