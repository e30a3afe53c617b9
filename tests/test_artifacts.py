"""Artifact store: versions, integrity check before unpickling, version warnings, listing."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from models import artifacts
from models.artifacts import ArtifactIntegrityError, LibraryVersionWarning, list_artifacts, load, save
from models.io_utils import sha256_file, write_json_atomic

UNPICKLED = {"count": 0}


def _trip() -> str:
    """Called by pickle when a Trap is loaded: proves whether unpickling happened."""
    UNPICKLED["count"] += 1
    return "tripped"


class Trap:
    def __reduce__(self):
        return (_trip, ())


def test_save_twice_gives_two_versions_latest_is_second(tmp_path):
    p1 = save({"w": np.arange(3)}, "orient", tmp_path, dataset={"id": "ds1", "checksum": "abc"})
    p2 = save({"w": np.arange(4)}, "orient", tmp_path, metrics={"mae_deg": 12.5})
    assert (p1.name, p2.name) == ("v0001", "v0002")
    model, card = load("orient", root=tmp_path)
    assert card["version"] == "v0002"
    np.testing.assert_array_equal(model["w"], np.arange(4))
    model1, card1 = load("orient", 1, root=tmp_path)
    np.testing.assert_array_equal(model1["w"], np.arange(3))
    assert card1["dataset"] == {"id": "ds1", "checksum": "abc"}
    assert card1["sha256"] == sha256_file(p1 / "model.joblib")
    for key in ("python", "numpy", "scipy", "sklearn", "joblib", "hullforge"):
        assert key in card1["libraries"]
    assert card1["created"].endswith("+00:00")
    assert not [p for p in (tmp_path / "orient").iterdir() if p.name.startswith(".")]  # no temp dirs left


def test_latest_skips_invalid_card_and_never_overwrites(tmp_path):
    save(1, "m", tmp_path)
    p2 = save(2, "m", tmp_path)
    (p2 / "card.json").write_text("{broken", encoding="utf-8")
    model, card = load("m", root=tmp_path)
    assert (model, card["version"]) == (1, "v0001")
    p3 = save(3, "m", tmp_path)  # the broken v0002 still occupies its number
    assert p3.name == "v0003"
    assert load("m", root=tmp_path)[0] == 3


def test_tampered_model_refused_before_unpickling(tmp_path):
    path = save(Trap(), "trap", tmp_path)
    UNPICKLED["count"] = 0
    model, _ = load("trap", root=tmp_path)  # the trap works when the file is intact
    assert model == "tripped" and UNPICKLED["count"] == 1

    model_file = path / "model.joblib"
    model_file.write_bytes(model_file.read_bytes() + b"\x00")  # still unpicklable, but not ours
    expected = json.loads((path / "card.json").read_text())["sha256"]
    UNPICKLED["count"] = 0
    with pytest.raises(ArtifactIntegrityError) as err:
        load("trap", root=tmp_path)
    assert UNPICKLED["count"] == 0
    msg = str(err.value)
    assert str(model_file) in msg and expected in msg and sha256_file(model_file) in msg


def test_library_version_mismatch_warns(tmp_path):
    path = save([1, 2], "lib", tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error", LibraryVersionWarning)
        load("lib", root=tmp_path)  # same environment: no warning
    card = json.loads((path / "card.json").read_text())
    card["libraries"]["numpy"] = "0.0.1"
    write_json_atomic(path / "card.json", card)
    with pytest.warns(LibraryVersionWarning, match="numpy 0.0.1"):
        model, _ = load("lib", root=tmp_path)
    assert model == [1, 2]


def test_list_and_env_root(tmp_path, monkeypatch):
    monkeypatch.setenv(artifacts.ENV_ROOT, str(tmp_path / "env_root"))
    save("a", "alpha")
    save("b", "alpha", metrics={"acc": 0.5})
    save("c", "beta")
    rows = list_artifacts()
    listed = [(r["name"], r["version"]) for r in rows]
    assert listed == [("alpha", "v0001"), ("alpha", "v0002"), ("beta", "v0001")]
    assert rows[1]["metrics"] == {"acc": 0.5}
    assert {"name", "version", "created", "metrics"} <= set(rows[0])
    assert list_artifacts(tmp_path / "nowhere") == []


def test_bad_name_and_missing_version(tmp_path):
    with pytest.raises(ValueError, match="name"):
        save(1, "../escape", tmp_path)
    with pytest.raises(artifacts.ArtifactNotFoundError):
        load("nothing", root=tmp_path)
    save(1, "m", tmp_path)
    with pytest.raises(artifacts.ArtifactNotFoundError):
        load("m", "v0009", root=tmp_path)


def test_params_default_from_get_params(tmp_path):
    from sklearn.linear_model import Ridge

    path = save(Ridge(alpha=3.0), "ridge", tmp_path)
    card = json.loads((path / "card.json").read_text())
    assert card["params"]["alpha"] == 3.0
    assert card["model_class"] == "sklearn.linear_model._ridge.Ridge"
