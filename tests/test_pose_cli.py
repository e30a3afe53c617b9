"""End to end: tiny dataset -> train -> ``hullforge evaluate`` (Table 2 report) -> ``hullforge pose`` on
silhouette PNGs written to disk from a test-split frame."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from hullforge.cli import main

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def trained(tmp_path_factory, body_model_dir):
    pytest.importorskip("bpy", reason="the tiny dataset is rendered with Blender (pip bpy)")
    root = Path(body_model_dir).parent.parent            # artifacts root holding body_pca/vNNNN
    mp = pytest.MonkeyPatch()
    mp.setenv("HULLFORGE_ARTIFACTS", str(root))
    out = tmp_path_factory.mktemp("data") / "tiny"
    try:
        assert main(["datasets", "build", "--config", "tiny", "--out", str(out), "--quiet"]) == 0
        assert main(["train", "--dataset", str(out), "--models", "rf,rvm", "--artifacts", str(root),
                     "--report", str(out.parent / "train_report"), "--rf-params", '{"n_estimators": 30}']) == 0
        yield root, out
    finally:
        mp.undo()


def test_evaluate_writes_table2_report(trained, tmp_path):
    root, ds = trained
    rep = tmp_path / "report"
    assert main(["evaluate", "--dataset", str(ds), "--artifacts", str(root), "--report", str(rep)]) == 0
    md = (rep / "pose.md").read_text()
    assert "| GT |" in md and "| pred |" in md and "75.03" in md          # ours beside the paper's
    rows = json.loads((rep / "pose.json").read_text())["rows"]
    assert {r["orientation"] for r in rows} == {"GT", "pred"}
    for r in rows:
        assert 0 < r["before_mm"] < 1000 and 0 < r["after_mm"] < 1000 and 0 <= r["pck_after"] <= 1
    assert list(rep.glob("pose_*.png"))
    from models import artifacts

    runtime, card = artifacts.load("pose_runtime", root=root)
    assert len(runtime["bandwidths"]) == 31 and card["dataset"]["id"]


def test_pose_cli_on_silhouettes_from_disk(trained, tmp_path, body_model):
    from PIL import Image

    from datagen.render import make_renderer
    from models.camera import load_rig
    from models.skeleton import skin

    root, ds = trained
    manifest = json.loads((ds / "manifest.json").read_text())
    task = next(t for t in manifest["tasks"] if t["split"] == "test")
    with h5py.File(ds / task["file"], "r") as h:
        rot = h["frames/rotations"][0].astype(np.float64)
        rootpos = h["frames/root"][0].astype(np.float64)
        shape = h["frames/shape"][0].astype(np.float64)
        truth = h["frames/joints"][0].astype(np.float64)
    cams = load_rig(ds / "rig.json")
    heads, _ = body_model.bones(shape)
    verts = skin(body_model.vertices(shape), heads, body_model.weights_idx, body_model.weights_val, rot, rootpos)
    masks = make_renderer(manifest["config"].get("renderer", "blender")).render(verts, body_model.faces, cams)
    sil = tmp_path / "sil"
    sil.mkdir()
    for cam, m in zip(cams, masks, strict=True):
        Image.fromarray((np.asarray(m) * 255).astype(np.uint8)).save(sil / f"{cam.name}.png")
    out = tmp_path / "result.json"
    assert main(["pose", "--silhouettes", str(sil), "--cameras", str(ds / "rig.json"), "--out", str(out),
                 "--png", "--artifacts", str(root)]) == 0
    res = json.loads(out.read_text())
    after = np.array(res["joints_after_fit"])
    assert after.shape == (17, 3) and np.array(res["joints_before_fit"]).shape == (17, 3)
    assert np.linalg.norm(after - truth, axis=1).mean() < 0.4       # tiny models: a sanity bound, not accuracy
    assert set(res["timings_s"]) >= {"carve", "descriptors", "orientation", "classification", "mean_shift", "fit"}
    assert res["inputs"]["silhouettes"] == [f"{c.name}.png" for c in cams]
    assert out.with_suffix(".png").stat().st_size > 1000


def test_pose_cli_missing_silhouettes_is_a_clear_error(trained, tmp_path, capsys):
    root, ds = trained
    (tmp_path / "empty").mkdir()
    rc = main(["pose", "--silhouettes", str(tmp_path / "empty"), "--cameras", str(ds / "rig.json"),
               "--out", str(tmp_path / "r.json"), "--artifacts", str(root)])
    assert rc == 2
    assert "expected 4 PNG silhouettes" in capsys.readouterr().err
