"""``hullforge evaluate``: any part / orientation artifact on any dataset split, calibration only on a train
split, ``pose_runtime`` replaced only when asked, mixed training data refused unless allowed.

The slow tests build the tiny Blender dataset once (as ``tests/hullforge/test_pose_cli.py`` does) and train all four
models on it; edited copies of its manifest make the test-only and the "other dataset" cases.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from hullforge.cli import main
from tests.conftest import copy_artifacts
from training.pose_eval import (
    CalibrationError,
    EvalOptions,
    EvaluateError,
    MixedModelsError,
    check_same_training_data,
    evaluate,
    model_aliases,
    parse_model_spec,
)


# ------------------------------------------------------------------ fast: argument and card logic
def test_model_specs_map_aliases_and_versions():
    parts, orient = model_aliases()
    assert parts == {"rf": "parts_rf", "svm": "parts_svm"}
    assert orient == {"rvm": "orientation_rvm", "linear": "orientation_linear"}
    assert parse_model_spec("svm", parts, "parts") == ("parts_svm", "latest")
    assert parse_model_spec("rf:3", parts, "parts") == ("parts_rf", "3")
    assert parse_model_spec("my_parts:v0002", parts, "parts") == ("my_parts", "v0002")
    with pytest.raises(ValueError, match="--parts"):
        parse_model_spec(":2", parts, "parts")
    pin = "ab" * 32
    assert parse_model_spec(f"rf:v0002@{pin}", parts, "parts") == ("parts_rf", f"v0002@{pin}")
    assert parse_model_spec(f"rf@{pin}", parts, "parts") == ("parts_rf", f"latest@{pin}")
    with pytest.raises(ValueError, match="SHA256"):
        parse_model_spec("rf:2@", parts, "parts")


def _card(name, ds_id, checksum):
    return {"name": name, "version": "v0001", "dataset": {"id": ds_id, "checksum": checksum}}


def test_mixed_training_data_is_named_and_refused():
    o = _card("orientation_rvm", "a-1", "aa" * 32)
    assert check_same_training_data(o, _card("parts_rf", "a-1", "aa" * 32)) is True
    p = _card("parts_rf", "b-2", "bb" * 32)
    with pytest.raises(MixedModelsError) as exc:
        check_same_training_data(o, p)
    msg = str(exc.value)
    assert "a-1" in msg and "b-2" in msg and "--allow-mixed" in msg
    assert check_same_training_data(o, p, allow_mixed=True) is False
    # the same id with another manifest (a rebuilt dataset) is other data too
    with pytest.raises(MixedModelsError):
        check_same_training_data(o, _card("parts_rf", "a-1", "cc" * 32))


def test_options_are_frozen_and_the_train_split_is_refused_before_any_file_is_read(tmp_path):
    opts = EvalOptions(split="train", report=tmp_path / "r")
    with pytest.raises(dataclasses.FrozenInstanceError):
        opts.split = "test"  # type: ignore[misc]
    with pytest.raises(EvaluateError, match="split 'train': expected 'val' or 'test'"):
        evaluate(tmp_path / "no_such_dataset", opts)
    assert not (tmp_path / "r").exists()
    assert EvalOptions().split == "test" and EvalOptions().parts == "rf" and EvalOptions().max_turn_deg_s > 0


# ------------------------------------------------------------------ slow: the tiny dataset, real models
@pytest.fixture(scope="module")
def trained(tmp_path_factory, tiny_trained):
    return copy_artifacts(tiny_trained, tmp_path_factory.mktemp("evaluate") / "artifacts"), tiny_trained.dataset


def _copy_dataset(src: Path, dst: Path, edit) -> Path:
    """A copy of dataset ``src`` whose manifest ``edit(manifest)`` changes (shards unchanged)."""
    shutil.copytree(src, dst)
    m = json.loads((dst / "manifest.json").read_text())
    edit(m)
    (dst / "manifest.json").write_text(json.dumps(m))
    return dst


def _test_only(m):
    """Drop the train split: its subjects and tasks (a capture-like dataset with nothing to learn from)."""
    m["id"] += "-testonly"
    m["split"]["train"]["subjects"] = []
    m["tasks"] = [t for t in m["tasks"] if t["split"] != "train"]


def _versions(root: Path, name: str) -> list[str]:
    d = root / name
    return sorted(p.name for p in d.iterdir() if p.name.startswith("v")) if d.is_dir() else []


def _evaluate(root, ds, report, *extra):
    return main(["evaluate", "--dataset", str(ds), "--artifacts", str(root), "--report", str(report), *extra])


@pytest.mark.slow
@pytest.mark.parametrize("parts", ["rf", "svm"])
def test_rf_and_svm_are_both_evaluable(trained, tmp_path, parts):
    root, ds = trained
    assert _evaluate(root, ds, tmp_path, "--parts", parts, "--orientation", "linear" if parts == "svm" else "rvm") == 0
    res = json.loads((tmp_path / "pose.json").read_text())
    assert res["models"]["parts"]["name"] == f"parts_{parts}"
    assert res["models"]["orientation"]["name"] == ("orientation_linear" if parts == "svm" else "orientation_rvm")
    card = json.loads((root / f"parts_{parts}" / "v0001" / "card.json").read_text())
    # the stored-descriptor score is the one training reported on the same test voxels
    assert res["parts"]["stored descriptors"]["accuracy"] == pytest.approx(card["metrics"]["test"]["accuracy"])
    for k in ("pipeline, GT orientation", "pipeline, pred orientation"):
        assert 0.05 < res["parts"][k]["accuracy"] <= 1
        assert set(res["parts"][k]["per_part"]) >= {"L_Knee", "R_Foot", "LU_Torso"}
    assert {r["orientation"] for r in res["rows"]} == {"GT", "pred", "pred+seq"}
    assert all(0 < r["after_mm"] < 1000 for r in res["rows"])
    # a sequence with no flip resolved is the regressor alone, the same numbers; a flipped one is not
    by = {(r["orientation"], r["sequence"]): r for r in res["rows"]}
    for (mode, seq), r in by.items():
        if mode == "pred+seq":
            same_yaw = r["orientation_err_deg"] == by[("pred", seq)]["orientation_err_deg"]
            assert (r["after_mm"] == by[("pred", seq)]["after_mm"]) == same_yaw, seq
    assert res["orientation"]["with_sequence_flips"]["all"]["n_frames"] == res["orientation"]["all"]["n_frames"]
    ori = res["orientation"]
    assert set(ori["by_sequence"]) and all(0 <= ori["all"][f"error_deg_{a}"] <= 180 for a in "xyz")
    for png in ("confusion_parts.png", "recall_parts.png"):
        assert (tmp_path / png).stat().st_size > 5000
    assert list(tmp_path.glob("orientation_*.png")) and list(tmp_path.glob("pose_*.png"))
    md = (tmp_path / "pose.md").read_text()
    assert "Per-part recall" in md and "| GT |" in md and "75.03" in md


@pytest.mark.slow
def test_val_split_pinned_versions_and_yaw_hypotheses(trained, tmp_path):
    root, ds = trained
    assert _evaluate(root, ds, tmp_path, "--split", "val", "--parts", "parts_rf:1", "--orientation", "rvm:v0001",
                     "--yaw-hypotheses") == 0
    res = json.loads((tmp_path / "pose.json").read_text())
    assert res["split"] == "val" and res["models"]["parts"]["version"] == "v0001"
    assert {r["orientation"] for r in res["rows"]} == {"GT", "pred", "pred+seq", "pred+yaw"}
    hyp = res["orientation"]["with_yaw_hypotheses"]["all"]
    assert hyp["n_frames"] == res["orientation"]["all"]["n_frames"] and 0 <= hyp["error_deg_z"] <= 180
    assert "pipeline, pred+yaw orientation" in res["parts"] and "re-chosen among hypotheses" in (
        tmp_path / "pose.md").read_text()
    assert {r["sequence"].split()[1] for r in res["rows"]} == set(json.loads((ds / "manifest.json").read_text())
                                                                    ["split"]["val"]["sequences"])


def test_yaw_hypotheses_leave_the_regressor_rows_alone(trained, tmp_path):
    """--yaw-hypotheses adds 'pred+yaw' rows and (with --save-runtime) a runtime that uses them; the 'pred'
    rows stay the regressor alone (they once silently took the hypotheses too)."""
    from models.store import artifacts

    root, ds = trained
    assert _evaluate(root, ds, tmp_path / "plain", "--split", "val") == 0
    assert _evaluate(root, ds, tmp_path / "hyp", "--split", "val", "--yaw-hypotheses", "--save-runtime") == 0
    rows = {d: {(r["orientation"], r["sequence"]): r for r in json.loads((tmp_path / d / "pose.json").read_text())
                ["rows"]} for d in ("plain", "hyp")}
    for key, r in rows["plain"].items():
        assert rows["hyp"][key]["after_mm"] == r["after_mm"], key
    rt, _ = artifacts.load("pose_runtime", root=root)
    assert rt.get("yaw_hypotheses") is True


@pytest.mark.slow
def test_pose_runtime_replaced_only_with_save_runtime(trained, tmp_path):
    root, ds = trained
    before = _versions(root, "pose_runtime")
    assert _evaluate(root, ds, tmp_path / "a") == 0
    assert _versions(root, "pose_runtime") == before
    assert json.loads((tmp_path / "a" / "pose.json").read_text())["calibration"]["saved"] is None
    assert _evaluate(root, ds, tmp_path / "b", "--save-runtime") == 0
    after = _versions(root, "pose_runtime")
    assert len(after) == len(before) + 1
    from models.store import artifacts

    runtime, card = artifacts.load("pose_runtime", root=root)
    manifest = json.loads((ds / "manifest.json").read_text())
    assert card["dataset"]["id"] == manifest["id"] and runtime["calibration_split"] == "train"
    assert runtime["calibration_frames"] == sum(t["n_frames"] for t in manifest["tasks"] if t["split"] == "train")
    assert card["extra"]["models"] == {"orientation": ["orientation_rvm", "v0001"], "parts": ["parts_rf", "v0001"]}


@pytest.mark.slow
def test_test_only_dataset_never_calibrates_on_itself(trained, tmp_path, capsys):
    root, ds = trained
    only = _copy_dataset(ds, tmp_path / "testonly", _test_only)
    # scored with the models' own training data as calibration
    assert _evaluate(root, only, tmp_path / "r") == 0
    res = json.loads((tmp_path / "r" / "pose.json").read_text())
    train_id = json.loads((ds / "manifest.json").read_text())["id"]
    assert res["dataset"]["id"].endswith("-testonly") and res["calibration"]["dataset_id"] == train_id
    assert res["runtime"]["calibration_dataset"] == train_id
    # asked to calibrate on it: refused, nothing saved
    before = _versions(root, "pose_runtime")
    capsys.readouterr()
    assert _evaluate(root, only, tmp_path / "r2", "--calibrate-on", str(only), "--save-runtime") == 2
    err = capsys.readouterr().err
    assert "no train frames" in err and "testonly" in err
    assert _versions(root, "pose_runtime") == before
    with pytest.raises(CalibrationError):
        from training.pose_eval import calibrate
        from training.reader import open_dataset

        calibrate(open_dataset(only), None)


@pytest.mark.slow
def test_missing_training_data_is_a_clear_error(trained, tmp_path, capsys):
    root, ds = trained
    art = tmp_path / "art"
    shutil.copytree(root, art)
    card_path = art / "parts_rf" / "v0001" / "card.json"
    card = json.loads(card_path.read_text())
    card["extra"]["dataset_root"] = str(tmp_path / "gone")
    card_path.write_text(json.dumps(card))
    assert _evaluate(art, ds, tmp_path / "r") == 2
    err = capsys.readouterr().err
    assert "gone" in err and "--calibrate-on" in err
    assert _evaluate(art, ds, tmp_path / "r", "--calibrate-on", str(ds)) == 0


@pytest.mark.slow
def test_mixed_models_refused_unless_allowed(trained, tmp_path, capsys):
    root, ds = trained
    art = tmp_path / "art"
    shutil.copytree(root, art)
    other = _copy_dataset(ds, tmp_path / "other", lambda m: m.update(id=m["id"] + "-other"))
    assert main(["train", "--dataset", str(other), "--models", "rvm", "--artifacts", str(art),
                 "--report", str(tmp_path / "train_other")]) == 0
    capsys.readouterr()
    assert _evaluate(art, ds, tmp_path / "r") == 2            # latest rvm (v0002) is from the other dataset
    err = capsys.readouterr().err
    train_id = json.loads((ds / "manifest.json").read_text())["id"]
    assert "orientation_rvm v0002" in err and "parts_rf v0001" in err and f"{train_id}-other" in err
    assert "--allow-mixed" in err and not (tmp_path / "r" / "pose.json").exists()
    assert _evaluate(art, ds, tmp_path / "r", "--orientation", "rvm:1") == 0
    assert _evaluate(art, ds, tmp_path / "r3", "--allow-mixed") == 0
    res = json.loads((tmp_path / "r3" / "pose.json").read_text())
    assert res["same_training_data"] is False and res["models"]["orientation"]["version"] == "v0002"



def _bvh_joints(path):
    """(F, 17, 3) evaluation joints of a BVH written by ``models.pose.bvh_export`` (the head top is its End Site)."""
    from datagen.mocap.bvh import load_bvh
    from datagen.preview.rerender import motion_from_bvh
    from models.body.skeleton import BONE_INDEX, h36m_from_bones, pose_skeleton
    from models.pose.bvh_export import M_BVH

    heads, R, root = motion_from_bvh(path)
    bvh = load_bvh(path)
    tails = heads.copy()
    tails[BONE_INDEX["Head"]] += M_BVH @ bvh.end_sites[bvh.index("Head")]
    ph, pt = pose_skeleton(heads, tails, R, root)
    return h36m_from_bones(ph, pt)


@pytest.mark.slow
def test_evaluate_writes_each_sequence_as_bvh(trained, tmp_path):
    from datagen.mocap.bvh import load_bvh
    from training.pose_eval import iter_frames
    from training.reader import open_dataset

    root, ds = trained
    assert _evaluate(root, ds, tmp_path, "--bvh") == 0
    res = json.loads((tmp_path / "pose.json").read_text())
    rows = {r["sequence"]: r for r in res["rows"] if r["orientation"] == "pred"}
    files = res["bvh"]["files"]
    assert len(files) == len(rows) and res["bvh"]["dir"] == str(tmp_path / "bvh")
    truth: dict[str, list] = {}
    for fr in iter_frames(open_dataset(ds), "test"):
        truth.setdefault(f"s{fr['subject']:03d}_{fr['sequence']}.bvh", []).append(fr["joints"])
    for seq, row in rows.items():
        subject, sequence = seq.split(" ", 1)
        name = f"s{int(subject[1:]):03d}_{sequence}.bvh"
        assert name in files
        assert load_bvh(tmp_path / "bvh" / name).n_frames == row["frames"] == len(truth[name])
        # the file's own motion is as close to the truth as the evaluation's estimate (warm-up frames are
        # refitted on the subject skeleton, which can only bring them closer; measured 50 vs 67 mm on the
        # built-in data); wrong axes or rotation order would put it hundreds of millimetres off
        err = 1000 * np.linalg.norm(_bvh_joints(tmp_path / "bvh" / name) - np.stack(truth[name]), axis=2).mean()
        assert err < row["after_mm"] + max(15.0, 0.25 * row["after_mm"]), (name, err, row["after_mm"])
        assert err < 250.0, (name, err)


def test_a_sha256_pin_is_honoured(trained, tmp_path, capsys):
    from training.pose_eval import load_model

    root, ds = trained
    sha = json.loads((root / "parts_rf" / "v0001" / "card.json").read_text())["sha256"]
    model, card = load_model("parts_rf", f"v0001@{sha}", "parts", root)
    assert card["version"] == "v0001" and card["sha256"] == sha
    assert _evaluate(root, ds, tmp_path / "r", "--parts", f"rf:1@{'0' * 64}") == 2
    err = capsys.readouterr().err
    assert "0" * 64 in err and "pinned" in err and not (tmp_path / "r" / "pose.json").exists()
