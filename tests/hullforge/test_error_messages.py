"""Forged and damaged inputs through the real verbs: each exits 2 with one ``hullforge: error:`` line that names
the file and the field (or the flag) and says what was expected. One case per family of refusal: model files
and cards, the body model, rigs, calibrations, masks, configs, shards with their manifest's sha256 updated,
and training parameters."""

from __future__ import annotations

import hashlib
import json
import pickle
from pathlib import Path

import numpy as np
import pytest

import hullforge.cli as cli
from models.body.model import N_BODY, N_BONES, save_body_model
from models.body.parts import N_PARTS
from models.estimators.orientation import OrientationRegressor
from models.estimators.part_classifier import PartClassifier
from models.hull.camera import save_rig
from models.offline import dataset_format as fmt
from models.offline.camera_rigs import default_rig
from models.store import artifacts
from models.store.files import sha256_file, write_json_atomic


def _body_arrays(K=3, rng=None):
    """A body model file's arrays with the right shapes and ranges (random values: only loading is tested)."""
    rng = rng or np.random.default_rng(0)
    D = (N_BODY + 2 * N_BONES) * 3
    return {"mean": rng.normal(size=D), "components": np.linalg.qr(rng.normal(size=(D, K)))[0].T,
            "sigma": np.ones(K), "explained_variance_ratio": np.full(K, 0.1),
            "faces": rng.integers(0, N_BODY, (50, 3)).astype(np.int32),
            "weights_idx": rng.integers(0, N_BONES, (N_BODY, 2)).astype(np.int32),
            "weights_val": np.full((N_BODY, 2), 0.5, np.float32),
            "labels": rng.integers(0, N_PARTS, N_BODY).astype(np.int8), "roll": np.zeros(N_BONES)}


@pytest.fixture(scope="module")
def genuine(tmp_path_factory):
    """An artifacts root with a part forest, a linear orientation regressor and a body model, plus a rig and
    one mask per camera: ``hullforge pose`` gets as far as each forged file."""
    base = tmp_path_factory.mktemp("genuine")
    rng = np.random.default_rng(0)
    X = rng.random((300, 1600)).astype(np.float32)
    parts = PartClassifier(rf_params={"n_estimators": 2, "max_depth": 4}, n_jobs=1).fit(X, np.arange(300) % N_PARTS)
    root = base / "artifacts"
    artifacts.save(parts, "parts_rf", root)
    artifacts.save(OrientationRegressor(kind="linear", angular_bins=8).fit(rng.random((60, 400)),
                                                                           rng.uniform(-3, 3, (60, 3))),
                   "orientation_linear", root)
    save_body_model(_body_arrays(), {}, root)
    from PIL import Image

    cams = default_rig(64, 48, f=50.0)
    save_rig(base / "rig.json", cams)
    (base / "masks").mkdir()
    for c in cams:
        m = np.zeros((48, 64), np.uint8)
        m[10:40, 25:40] = 255
        Image.fromarray(m).save(base / "masks" / f"{c.name}.png")
    return base


def _copy(genuine: Path, tmp_path: Path) -> Path:
    import shutil

    shutil.copytree(genuine, tmp_path / "in")
    return tmp_path / "in"


def _pose(d: Path) -> list[str]:
    return ["pose", "--silhouettes", str(d / "masks"), "--cameras", str(d / "rig.json"), "--out",
            str(d / "out.json"), "--artifacts", str(d / "artifacts"), "--orientation-model", "orientation_linear"]


def _reseal(vdir: Path, **fields) -> None:
    """The card's sha256 set to its model file's, as anyone who can write the artifacts folder can."""
    card = json.loads((vdir / "card.json").read_text())
    card.update(fields)
    card["sha256"] = sha256_file(vdir / card["model_file"])
    write_json_atomic(vdir / "card.json", card)


def _parts(d):
    return d / "artifacts" / "parts_rf" / "v0001"


def _body(d):
    return d / "artifacts" / "body_pca" / "v0001"


def pickled_model(d):
    (_parts(d) / "model.npz").unlink()
    (_parts(d) / "model.joblib").write_bytes(pickle.dumps({"w": 1}))
    _reseal(_parts(d), model_file="model.joblib")
    return _pose(d), _parts(d) / "card.json", ["field 'model_file' is 'model.joblib', a pickle, expected a .npz"]


def card_format_of_another_file(d):
    _reseal(_parts(d), model_format="hullforge-npz/1")
    return _pose(d), _parts(d) / "card.json", ["field 'model_format' is 'hullforge-npz/1', but model.npz is "
                                               "'hullforge-npz/2'"]


def card_format_unknown(d):
    _reseal(_parts(d), model_format=7)
    return _pose(d), _parts(d) / "card.json", ["field 'model_format' is 7, expected one of"]


def card_cut_in_a_character(d):
    (_parts(d) / "card.json").write_bytes((_parts(d) / "card.json").read_bytes()[:40] + b"\xe2\x82")
    return _pose(d), _parts(d) / "card.json", ["no valid version of artifact 'parts_rf' (newest:", "unreadable card"]


def _edit_body(d, edit):
    p = _body(d) / "body_pca.npz"
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    edit(arrays)
    np.savez(p, **arrays)
    _reseal(_body(d))


def body_nan(d):
    _edit_body(d, lambda a: a["mean"].__setitem__(slice(-10, None), np.nan))
    return _pose(d), _body(d) / "body_pca.npz", ["body model field 'mean': expected shape (40326,) of finite numbers",
                                                        "with non-finite values"]


def body_wrong_shape(d):
    _edit_body(d, lambda a: a.update(sigma=np.ones(2)))
    return _pose(d), _body(d) / "body_pca.npz", ["body model field 'sigma': expected shape (3,)", "got shape (2,)"]


def body_truncated(d):
    p = _body(d) / "body_pca.npz"
    p.write_bytes(p.read_bytes()[:5000])
    _reseal(_body(d))
    return _pose(d), p, ["unreadable body model file"]


def rig_long_number(d):
    r = d / "rig.json"
    r.write_text(r.read_text().replace('"width": 64', '"width": ' + "1" * 5000, 1))
    return _pose(d), r, ["not valid JSON", "4300 digits"]


def mask_truncated(d):
    p = d / "masks" / "C2.png"
    p.write_bytes(p.read_bytes()[:60])
    return _pose(d), p, ["corrupt PNG"]


def calibration_not_utf8(d):
    c = d / "calib.txt"
    c.write_bytes(b"0\n1 0 0\n\xe2\x82")
    return ["rig", "import-calib", str(c), "--masks", str(d / "masks"), "--out", str(d / "r.json")], c, \
        ["not UTF-8 text (byte 8)"]


def config_long_number(d):
    c = d / "cfg.toml"
    c.write_text("name = 'x'\nseed = " + "7" * 5000 + "\n")
    return ["datasets", "build", "--config", str(c), "--out", str(d / "ds"), "--quiet"], c, \
        ["field 'seed (line 2)': expected a number of at most 4300 digits"]


def _train(d, *extra):
    return ["train", "--dataset", str(d / "nowhere"), "--artifacts", str(d / "out"), *extra]


def rf_params_too_many_trees(d):
    return _train(d, "--rf-params", '{"n_estimators": 1000000000000}'), None, \
        ["--rf-params: n_estimators 1000000000000, expected an integer in [1, 10000]"]


def svm_params_unknown(d):
    return _train(d, "--svm-params", '{"bogus": 1}'), None, \
        ["--svm-params: unknown parameter 'bogus' for OneVsRestCalibratedSVM; expected one of ['C',"]


CASES = [pickled_model, card_format_of_another_file, card_format_unknown, card_cut_in_a_character, body_nan,
         body_wrong_shape, body_truncated, rig_long_number, mask_truncated, calibration_not_utf8,
         config_long_number, rf_params_too_many_trees, svm_params_unknown]


def _one_error_line(capsys, argv) -> str:
    code = cli.main(argv)
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith(("WARNING", "INFO"))]
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("hullforge: error: "), err
    return lines[0]


@pytest.mark.parametrize("forge", CASES, ids=[c.__name__ for c in CASES])
def test_a_forged_input_is_one_line_naming_its_file_and_field(genuine, tmp_path, capsys, forge):
    d = _copy(genuine, tmp_path)
    argv, file, needles = forge(d)
    line = _one_error_line(capsys, argv)
    if file is not None:
        assert str(file) in line, line
    for n in needles:
        assert n in line, line
    assert not (d / "out.json").exists()


# -- shards rewritten with their manifest's sha256 and size updated --------------------------------------------
def _synthetic(tmp_path, **kw):
    from tests.dataset_fixture import write_dataset

    root = write_dataset(tmp_path / "ds", frames_per_task=2, n_samples=20, sc_dim=16, cyl_dim=8, **kw)
    man = json.loads((root / fmt.MANIFEST).read_text())
    fmt.write_merged(root, man)
    return root, man


def _forge_every_shard(root, man, edit):
    for task in man["tasks"]:
        import h5py

        with h5py.File(root / task["file"], "a") as h:
            edit(h)
        data = (root / task["file"]).read_bytes()
        task.update(sha256=hashlib.sha256(data).hexdigest(), bytes=len(data))
    write_json_atomic(root / fmt.MANIFEST, man)


def _set(name, value):
    def edit(h):
        a = h[name][()]
        a[...] = value
        h[name][...] = a
    return edit


@pytest.mark.parametrize("verb, edit, field, expected", [
    ("train linear", _set("frames/cylindrical", np.nan), "frames/cylindrical", "non-finite values (NaN or infinity)"),
    ("train linear", _set("frames/orientation", np.inf), "frames/orientation", "non-finite values"),
    ("train rf", _set("samples/label", 77), "samples/label", "labels 77..77, expected part indices 0..30"),
    ("train rf", _set("samples/index", 10**6), "samples/index", "sample indices outside their frame's voxels"),
    ("inspect", lambda h: h.attrs.modify("format", "x"), None, "attribute 'format' is 'x'"),
])
def test_a_forged_shard_is_one_line_naming_the_shard_and_dataset(tmp_path, capsys, verb, edit, field, expected):
    root, man = _synthetic(tmp_path)
    _forge_every_shard(root, man, edit)
    if verb == "inspect":
        argv = ["dataset", "inspect", str(root)]
    else:
        argv = ["train", "--dataset", str(root), "--models", verb.split()[1], "--artifacts", str(tmp_path / "a"),
                "--report", str(tmp_path / "r"), "--rf-params", '{"n_estimators": 2}']
    line = _one_error_line(capsys, argv)
    assert str(root / "shards") in line and ".h5: " in line and "file_image" not in line, line
    if field is not None:
        assert f"dataset {field!r}: " in line, line
    assert expected in line, line


def test_a_shard_that_is_not_hdf5_is_named_before_dataset_h5_reads_it(tmp_path, capsys):
    """dataset.h5's virtual datasets read a garbage shard deep inside h5py (an internal OSError): every shard
    it views is opened and checked first."""
    root, man = _synthetic(tmp_path)
    task = man["tasks"][0]
    (root / task["file"]).write_bytes(np.random.default_rng(0).bytes(4096))
    task.update(sha256=sha256_file(root / task["file"]), bytes=4096)
    write_json_atomic(root / fmt.MANIFEST, man)
    line = _one_error_line(capsys, ["dataset", "inspect", str(root)])
    assert line.startswith(f"hullforge: error: {root / task['file']}: not a readable HDF5 file"), line


@pytest.mark.parametrize("argv, expected", [
    (["train", "--dataset", "d", "--rf-params", '{"n_estimators": '],
     "hullforge train: error: argument --rf-params: expected a JSON object, got '{\"n_estimators\": '"),
    (["pose", "--seed", "x"], "hullforge pose: error: argument --seed: invalid int value: 'x'"),
    (["models", "unpack"], "hullforge models unpack: error: the following arguments are required: bundle"),
    (["nosuchverb"], "hullforge: error: argument command: invalid choice: 'nosuchverb'"),
])
def test_a_flag_argparse_refuses_is_one_line_not_the_usage(capsys, argv, expected):
    with pytest.raises(SystemExit) as stop:
        cli.main(argv)
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.count("\n") == 1 and err.startswith(expected), err
    assert err.rstrip().endswith("--help)") and "usage:" not in err


def test_a_broken_descriptor_config_in_the_manifest_is_named_not_replaced_by_the_defaults(tmp_path, capsys):
    """Training fits with the manifest's descriptor config and the classifier carries it to the runtime."""
    root, man = _synthetic(tmp_path)
    man["config"]["descriptors"] = {"n_samples": -5}
    write_json_atomic(root / fmt.MANIFEST, man)
    line = _one_error_line(capsys, ["train", "--dataset", str(root), "--models", "linear", "--artifacts",
                                    str(tmp_path / "a"), "--report", str(tmp_path / "r")])
    assert line == (f"hullforge: error: {root / fmt.MANIFEST}: field 'config.descriptors': DescriptorConfig: field "
                    "'n_samples' must be a positive integer, got -5"), line


def test_a_manifest_descriptor_config_other_than_the_shards_is_refused_naming_the_shard(tmp_path, capsys):
    root, man = _synthetic(tmp_path, stored_contexts=False)           # shards with a 'descriptors' attribute
    man["config"]["descriptors"] = {"n_samples": 21}                   # the shards say 20
    write_json_atomic(root / fmt.MANIFEST, man)
    line = _one_error_line(capsys, ["train", "--dataset", str(root), "--models", "linear", "--artifacts",
                                    str(tmp_path / "a"), "--report", str(tmp_path / "r")])
    assert line.startswith(f"hullforge: error: {root / 'shards'}/") and line.endswith(
        ".h5: attribute 'descriptors' has n_samples 20; the manifest's config.descriptors differs"), line
