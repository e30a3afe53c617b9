"""Artifact store: versions, integrity check, no code on load (planted pickles, symlinks), pins, listing."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from models.store import artifacts
from models.store.artifacts import (
    ArtifactError,
    ArtifactFormatError,
    ArtifactIntegrityError,
    ArtifactUnsafeError,
    LibraryVersionWarning,
    list_artifacts,
    load,
    save,
)
from models.store.files import sha256_file, write_json_atomic
from models.store.serialize import SerializationError
from tests import shared_paths


class Trap:
    """Unpickling this runs ``touch MARKER``: the marker file proves whether anything executed."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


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
    assert card1["sha256"] == sha256_file(p1 / "model.npz")
    assert card1["model_format"] == "hullforge-npz/2"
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


def test_untrusted_objects_are_refused_on_save(tmp_path):
    with pytest.raises(SerializationError, match="Trap"):
        save(Trap(tmp_path / "m"), "trap", tmp_path)
    assert not (tmp_path / "trap").exists() or not list((tmp_path / "trap").glob("v*"))


def _plant_pickle(vdir: Path, marker: Path, as_file: str) -> None:
    """Write a command-running pickle as ``as_file`` and point the card (hash updated) at it."""
    vdir.mkdir(parents=True, exist_ok=True)
    (vdir / as_file).write_bytes(pickle.dumps(Trap(marker)))
    card_path = vdir / "card.json"
    card = json.loads(card_path.read_text()) if card_path.exists() else {
        "name": vdir.parent.name, "version": vdir.name, "libraries": artifacts.library_versions()}
    card.update(model_file=as_file, sha256=sha256_file(vdir / as_file))
    write_json_atomic(card_path, card)


@pytest.mark.parametrize("as_file", ["model.npz", "model.joblib"])
def test_planted_pickle_with_updated_hash_runs_nothing(tmp_path, as_file):
    """The issue-10 attack: a pickle whose __reduce__ runs a command, its sha256 written into card.json."""
    marker = tmp_path / "pwned"
    pickle.loads(pickle.dumps(Trap(marker)))   # the trap is real: unpickling it runs the command
    assert marker.exists()
    marker.unlink()
    path = save({"w": np.arange(3)}, "parts_rf", tmp_path)
    _plant_pickle(path, marker, as_file)
    with pytest.raises(ArtifactFormatError, match="pickle") as err:
        load("parts_rf", root=tmp_path)
    assert str(path) in str(err.value)
    assert not marker.exists()


def test_planted_new_version_runs_nothing_and_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    save({"w": np.arange(3)}, "demo", tmp_path)
    _plant_pickle(tmp_path / "demo" / "v0002", marker, "model.joblib")   # becomes "latest"
    with pytest.raises(ArtifactFormatError, match="never loaded"):
        load("demo", root=tmp_path)
    # the planted card even claims the safe format and names an .npz: still only bytes, never unpickled
    card = json.loads((tmp_path / "demo" / "v0002" / "card.json").read_text())
    (tmp_path / "demo" / "v0002" / "model.npz").write_bytes(pickle.dumps(Trap(marker)))
    card.update(model_file="model.npz", model_format="hullforge-npz/1",
                sha256=sha256_file(tmp_path / "demo" / "v0002" / "model.npz"))
    write_json_atomic(tmp_path / "demo" / "v0002" / "card.json", card)
    with pytest.raises(ArtifactFormatError, match="looks like a pickle"):
        load("demo", root=tmp_path)
    assert not marker.exists()
    assert load("demo:v0001", root=tmp_path)[1]["version"] == "v0001"   # the genuine one still loads


def test_planted_pickle_in_a_fresh_process_runs_nothing(tmp_path):
    """Through the real entry points, in a fresh interpreter: models.load and PoseEstimator.load."""
    marker = tmp_path / "pwned"
    save({"w": 1}, "orientation_rvm", tmp_path)
    save({"w": 1}, "parts_rf", tmp_path)
    _plant_pickle(tmp_path / "parts_rf" / "v0002", marker, "model.joblib")
    code = ("import sys\nfrom models.store import artifacts\nfrom models.pose.estimator import PoseEstimator\n"
            "for f in (lambda: artifacts.load('parts_rf', root=sys.argv[1]),\n"
            "          lambda: PoseEstimator.load(artifacts_root=sys.argv[1])):\n"
            "    try:\n        f()\n    except artifacts.ArtifactFormatError as e:\n        print('refused', e)\n")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "PYTHONPATH": str(shared_paths.REPO)})
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("refused") == 2 and not marker.exists()


def test_version_symlinked_out_of_root_is_refused(tmp_path):
    root, outside = tmp_path / "art", tmp_path / "elsewhere"
    save({"w": np.arange(3)}, "m", root)
    evil = save({"w": np.arange(9)}, "m", outside)        # a valid artifact, but outside the root
    (root / "m" / "v0002").symlink_to(evil)
    with pytest.raises(ArtifactUnsafeError, match="outside the artifacts root"):
        load("m", root=root)                                # latest: refused, no silent fallback to v0001
    with pytest.raises(ArtifactUnsafeError):
        load("m", "v0002", root=root)
    # a model file symlinked out of the root, and a name folder that is a symlink out of it
    (root / "m" / "v0001" / "model.npz").unlink()
    (root / "m" / "v0001" / "model.npz").symlink_to(evil / "model.npz")
    with pytest.raises(ArtifactUnsafeError):
        load("m", 1, root=root)
    (root / "n").symlink_to(outside / "m")
    with pytest.raises(ArtifactUnsafeError):
        load("n", root=root)
    assert [r["name"] for r in list_artifacts(root)] == []   # listing skips them (and logs why)


def test_pinned_version_and_hash(tmp_path):
    p1 = save({"w": np.arange(3)}, "m", tmp_path)
    save({"w": np.arange(4)}, "m", tmp_path)
    sha1 = sha256_file(p1 / "model.npz")
    model, card = load(f"m:v0001@{sha1}", root=tmp_path)
    assert card["version"] == "v0001" and len(model["w"]) == 3
    assert load("m:1", root=tmp_path)[1]["version"] == "v0001"
    with pytest.raises(ArtifactUnsafeError, match="pinned"):
        load(f"m@{sha1}", root=tmp_path)                      # latest is v0002, not the pinned bytes
    with pytest.raises(ArtifactUnsafeError, match="pinned"):
        load("m", 2, root=tmp_path, sha256=sha1)
    for bad in ("m:v1x", "m@abc", "../m", "m:v0001@" + "G" * 64, ".hidden", "a/b"):
        with pytest.raises(ValueError):
            load(bad, root=tmp_path)


def test_tampered_model_refused_before_reading(tmp_path):
    path = save({"w": np.arange(3)}, "t", tmp_path)
    model_file = path / "model.npz"
    model_file.write_bytes(model_file.read_bytes() + b"\x00")
    expected = json.loads((path / "card.json").read_text())["sha256"]
    with pytest.raises(ArtifactIntegrityError) as err:
        load("t", root=tmp_path)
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


def test_library_versions_compared_are_those_the_loaded_objects_compute_with(tmp_path):
    """scikit-learn's version matters to its objects, not to the predict-only ones nor to plain data."""
    from sklearn.preprocessing import StandardScaler

    scaler = save(StandardScaler().fit(np.arange(6.0).reshape(3, 2)), "scaler", tmp_path)
    plain = save({"w": 1}, "plain", tmp_path)
    for path in (scaler, plain):
        card = json.loads((path / "card.json").read_text())
        card["libraries"]["sklearn"] = "0.0.1"
        write_json_atomic(path / "card.json", card)
    with pytest.warns(LibraryVersionWarning, match="sklearn 0.0.1"):
        load("scaler", root=tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error", LibraryVersionWarning)
        load("scaler", root=tmp_path, runtime=True)
        load("plain", root=tmp_path)
    card["libraries"]["numpy"] = "0.0.1"
    write_json_atomic(plain / "card.json", card)
    with pytest.warns(LibraryVersionWarning, match="numpy 0.0.1"):
        load("plain", root=tmp_path, runtime=True)


def test_recorded_library_versions_are_the_packages_own():
    """Read from the distributions' metadata (a load imports no scikit-learn for them): the same strings as each
    package's ``__version__``, so cards written before still compare equal."""
    import joblib
    import scipy
    import sklearn

    got = artifacts.library_versions()
    assert {k: got[k] for k in ("numpy", "scipy", "sklearn", "joblib")} == {
        "numpy": np.__version__, "scipy": scipy.__version__, "sklearn": sklearn.__version__,
        "joblib": joblib.__version__}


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
    for bad in ("../escape", "..", ".", "a/b", "", "-x", "x" * 129, "a\x00b"):
        with pytest.raises(ValueError, match="name"):
            save(1, bad, tmp_path)
    assert list(tmp_path.iterdir()) == []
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


def test_deeply_nested_json_in_a_card_or_model_file_is_an_artifact_error(tmp_path):
    """json.loads raises RecursionError (not ValueError) on deep nesting: still one error naming the file."""
    from models.store import serialize

    deep = "[" * 100_000 + "]" * 100_000
    p1 = save(1, "m", tmp_path)
    p2 = save(2, "m", tmp_path)
    (p2 / "card.json").write_text(deep, encoding="utf-8")
    with pytest.raises(ArtifactError, match=r"v0002/card.json: unreadable card"):
        load("m", 2, root=tmp_path)
    assert load("m", root=tmp_path)[0] == 1                       # latest skips the broken card
    assert [r["version"] for r in artifacts.list_artifacts(tmp_path)] == ["v0001"]
    arrays = {serialize.STATE_MEMBER: np.frombuffer(
        ('{"format": "hullforge-npz/1", "root": ' + deep + "}").encode(), np.uint8)}
    np.savez(p1 / "model.npz", **arrays)
    card = json.loads((p1 / "card.json").read_text())
    write_json_atomic(p1 / "card.json", {**card, "sha256": sha256_file(p1 / "model.npz")})
    with pytest.raises(ArtifactFormatError, match=r"v0001/model.npz: __state__ is not JSON"):
        load("m", 1, root=tmp_path)


def test_a_saved_version_folder_gets_the_umask_s_mode_not_0700(tmp_path):
    """Versions are assembled in a mkdtemp folder (0700) and renamed: others sharing the store must read them."""
    old = os.umask(0o022)
    try:
        vdir = save({"w": np.arange(3)}, "m", tmp_path)
        os.umask(0o027)
        vdir2 = save({"w": np.arange(3)}, "m", tmp_path)
    finally:
        os.umask(old)
    assert (vdir.stat().st_mode & 0o777, (vdir / "model.npz").stat().st_mode & 0o777) == (0o755, 0o644)
    assert ((vdir2.stat().st_mode & 0o777, (vdir2 / "card.json").stat().st_mode & 0o777)) == (0o750, 0o640)


def test_a_model_file_of_another_class_than_its_card_says_is_refused(tmp_path):
    """E.g. a parts model copied over an orientation model and the card's sha256 "fixed" by hand."""
    vdir = save({"w": np.arange(3)}, "m", tmp_path)
    card = json.loads((vdir / "card.json").read_text())
    assert card["model_class"] == "builtins.dict"
    write_json_atomic(vdir / "card.json", {**card, "model_class": "models.estimators.orientation.OrientationRegressor"})
    with pytest.raises(ArtifactFormatError, match=r"model.npz: holds a builtins.dict, its card says "
                                                  r"'models.estimators.orientation.OrientationRegressor'"):
        load("m", root=tmp_path)


def test_card_fields_of_the_wrong_type_make_the_card_invalid(tmp_path, capsys):
    """``models list`` crashed (AttributeError) on a card whose 'dataset' or 'metrics' was not an object."""
    from hullforge.cli import main

    v1 = save(1, "m", tmp_path)
    v2 = save(2, "m", tmp_path, metrics={"test": {"error_deg_x": "n/a", "error_deg_y": 1, "error_deg_z": 2}})
    card = json.loads((v1 / "card.json").read_text())
    write_json_atomic(v1 / "card.json", {**card, "dataset": "x"})
    with pytest.raises(ArtifactError, match=r"v0001/card.json: field 'dataset' must be a JSON object, got str"):
        load("m", 1, root=tmp_path)
    assert main(["models", "list", "--artifacts", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "v0001" not in out and "v0002" in out and out.splitlines()[-1].rstrip().endswith("?")
    assert load("m", root=tmp_path)[1]["version"] == v2.name


def test_a_killed_saves_temp_folder_is_removed_by_the_next_save_but_not_a_fresh_one_or_a_link(tmp_path):
    """A save killed mid-write leaves ``.tmp-*`` (a forest is ~290 MB); the next save of that name removes
    the stale ones, never a concurrent save's fresh folder nor anything a planted link points at."""
    root = tmp_path / "store"
    save({"w": np.arange(3)}, "m", root)
    stale, fresh = root / "m" / ".tmp-killed", root / "m" / ".tmp-running"
    for d in (stale, fresh):
        d.mkdir()
        (d / "model.npz").write_bytes(b"partial")
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "keep.txt").write_text("mine")
    (root / "m" / ".tmp-link").symlink_to(outside, target_is_directory=True)
    old = time.time() - 7 * 3600
    os.utime(stale, (old, old))
    os.utime(root / "m" / ".tmp-link", (old, old), follow_symlinks=False)
    os.utime(outside, (old, old))
    vdir = save({"w": np.arange(4)}, "m", root)
    assert vdir.name == "v0002" and load("m", root=root)[0]["w"].tolist() == [0, 1, 2, 3]
    assert not stale.exists() and (fresh / "model.npz").read_bytes() == b"partial"
    assert (outside / "keep.txt").read_text() == "mine" and (root / "m" / ".tmp-link").is_symlink()
