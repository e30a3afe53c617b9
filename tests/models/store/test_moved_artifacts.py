"""Artifacts whose cards and model files name the flat ``models.<module>`` class paths still load."""

import json

import numpy as np
import pytest

from models.store import artifacts, serialize
from tests import shared_paths

LEGACY = shared_paths.VENDORED / "legacy_artifacts"


@pytest.mark.parametrize("name,old", [("orientation_linear", "models.orientation.OrientationRegressor"),
                                      ("parts_rf", "models.part_classifier.PartClassifier")])
def test_an_artifact_naming_a_moved_class_loads_and_predicts_the_same(name, old):
    card = json.loads((LEGACY / name / "v0001" / "card.json").read_text())
    assert card["model_class"] == old                      # the fixture really names the old path
    model, _ = artifacts.load(name, root=LEGACY)
    assert f"{type(model).__module__}.{type(model).__qualname__}" == serialize.MOVED[old]
    ref = np.load(LEGACY / "inputs.npz")
    if name == "parts_rf":
        np.testing.assert_array_equal(model.predict_proba(ref["parts_X"]), ref["parts_p"])
    else:
        np.testing.assert_allclose(model.predict(ref["orientation_X"]), ref["orientation_y"], rtol=0, atol=1e-12)


def test_every_moved_path_maps_to_a_trusted_class():
    assert set(serialize.MOVED.values()) - {"models.body.model.BodyModel"} <= set(serialize.TRUSTED)
    assert not set(serialize.MOVED) & set(serialize.TRUSTED)


def test_an_unknown_old_path_is_still_refused():
    with pytest.raises(serialize.SerializationError, match="trusted"):
        serialize._resolve("models.kernels.Evil")
