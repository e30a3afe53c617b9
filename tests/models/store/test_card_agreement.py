"""A card must describe the model file beside it: its model_file and model_format are checked against the
file actually present, and a refused latest version says why, naming the card."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from models.store import serialize
from models.store.artifacts import ArtifactFormatError, ArtifactNotFoundError, load, save
from models.store.files import sha256_file, write_json_atomic


def _edit_card(vdir, **fields):
    card = json.loads((vdir / "card.json").read_text())
    card.update(fields)
    card["sha256"] = sha256_file(vdir / card["model_file"])
    write_json_atomic(vdir / "card.json", card)


@pytest.fixture()
def saved(tmp_path):
    return save({"w": np.arange(3.0)}, "demo", tmp_path)


@pytest.mark.parametrize("fields, expected", [
    ({"model_format": "hullforge-npz/9"}, "field 'model_format' is 'hullforge-npz/9', expected one of "
                                          "['hullforge-npz/1', 'hullforge-npz/2']"),
    ({"model_format": 2}, "field 'model_format' is 2, expected one of"),
    ({"model_format": None}, "field 'model_format' is None, expected one of"),
    ({"model_format": serialize.FORMAT_FULL_TREES}, "field 'model_format' is 'hullforge-npz/1', but model.npz is "
                                                    "'hullforge-npz/2' (a model file under another card?)"),
])
def test_a_card_format_other_than_the_file_s_is_refused_naming_the_card(saved, fields, expected):
    _edit_card(saved, **fields)
    with pytest.raises(ArtifactFormatError) as err:
        load("demo", root=saved.parent.parent)
    assert str(err.value).startswith(f"{saved / 'card.json'}: {expected}"), err.value
    assert "\n" not in str(err.value)


def test_a_full_tree_file_under_a_compact_card_is_refused_and_with_its_own_format_loads(saved):
    serialize.dump({"w": np.arange(3.0)}, saved / "model.npz", compact=False)
    _edit_card(saved)                                                       # card still says hullforge-npz/2
    with pytest.raises(ArtifactFormatError, match=r"'model_format' is 'hullforge-npz/2', but model\.npz is "
                                                  r"'hullforge-npz/1'"):
        load("demo", root=saved.parent.parent)
    _edit_card(saved, model_format=serialize.FORMAT_FULL_TREES)
    np.testing.assert_array_equal(load("demo", root=saved.parent.parent)[0]["w"], np.arange(3.0))


@pytest.mark.parametrize("model_file", ["model.joblib", "model.pkl"])
def test_a_pickled_model_file_is_named_a_pickle_not_a_format_mismatch(saved, model_file):
    (saved / "model.npz").unlink()
    (saved / model_file).write_bytes(pickle.dumps({"w": 1}))
    _edit_card(saved, model_file=model_file)                # model_format still claims the safe format
    with pytest.raises(ArtifactFormatError) as err:
        load("demo", root=saved.parent.parent)
    msg = str(err.value)
    assert msg.startswith(f"{saved / 'card.json'}: field 'model_file' is {model_file!r}, a pickle, expected a .npz "
                          "model file; pickles are never loaded"), msg
    assert "expected 'hullforge-npz" not in msg


def test_other_model_file_names_are_refused(saved):
    (saved / "model.npz").rename(saved / "model.bin")
    _edit_card(saved, model_file="model.bin")
    with pytest.raises(ArtifactFormatError, match=r"card\.json: field 'model_file' is 'model\.bin', expected a \.npz"):
        load("demo", root=saved.parent.parent)


def test_no_valid_version_says_why_the_newest_was_refused(saved):
    (saved / "card.json").write_bytes(b'{"name": "demo", "vers\xc3')          # cut inside a UTF-8 character
    with pytest.raises(ArtifactNotFoundError) as err:
        load("demo", root=saved.parent.parent)
    msg = str(err.value)
    assert msg.startswith(f"{saved.parent}: no valid version of artifact 'demo' (newest: {saved / 'card.json'}: "
                          "unreadable card ("), msg
    assert "\n" not in msg


@pytest.fixture(scope="module")
def custom_parts(tmp_path_factory):
    """A part forest saved under a name outside the prefix table (nothing in the name says what it holds)."""
    from models.body.parts import N_PARTS
    from models.estimators.part_classifier import PartClassifier

    root = tmp_path_factory.mktemp("custom")
    X = np.random.default_rng(0).random((200, 1600)).astype(np.float32)
    save(PartClassifier(rf_params={"n_estimators": 2, "max_depth": 3}, n_jobs=1).fit(X, np.arange(200) % N_PARTS),
         "my_model", root)
    return root / "my_model" / "v0001"


@pytest.mark.parametrize("fields, expected", [
    ({"model_class": "models.estimators.orientation.OrientationRegressor"},
     r"model\.npz: holds a models\.estimators\.part_classifier\.PartClassifier, its card says "
     r"'models\.estimators\.orientation\.OrientationRegressor'"),
    ({"model_class": ""}, r"card\.json: field 'model_class' is '', expected the dotted class"),
    ({"params": {"kind": "svm"}}, r"card\.json: field 'params\.kind' is 'svm', the model in model\.npz has kind 'rf'"),
])
def test_a_custom_named_model_must_agree_with_its_card(custom_parts, tmp_path, fields, expected):
    import shutil

    vdir = tmp_path / "my_model" / "v0001"
    shutil.copytree(custom_parts, vdir)
    card = json.loads((vdir / "card.json").read_text())
    params = {**card["params"], **fields.pop("params", {})}
    _edit_card(vdir, params=params, **fields)
    with pytest.raises(ArtifactFormatError, match=expected):
        load("my_model", root=tmp_path)
