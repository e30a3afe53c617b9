"""`hullforge render sheet`: one command writes a contact sheet for a built-in motion or a BVH frame."""

import numpy as np
from PIL import Image

from hullforge.cli import main
from tests.shared_paths import SHARED, requires_shared


def _check_sheet(path):
    img = np.asarray(Image.open(path).convert("L"))
    assert img.shape[1] > img.shape[0]  # 2 x 2 silhouettes beside the shaded view
    h, w = 120, 160
    for r, c in ((0, 0), (0, 1), (1, 0), (1, 1)):
        tile = img[r * (h + 4): r * (h + 4) + h, c * (w + 4): c * (w + 4) + w]
        assert (tile > 200).mean() > 0.01, "a silhouette tile is empty"


def test_sheet_builtin_motion(tmp_path, body_model_dir, monkeypatch):
    monkeypatch.setenv("HULLFORGE_ARTIFACTS", str(body_model_dir.parent.parent))
    out = tmp_path / "box.png"
    assert main(["render", "sheet", str(out), "--motion", "box", "--frame", "5", "--posing", "blender",
                 "--width", "160", "--height", "120"]) == 0
    _check_sheet(out)


@requires_shared("mocap/cmu/mb_converted_from_amc/13_17.bvh")
def test_sheet_cmu_boxing_frame(tmp_path, body_model_dir, monkeypatch):
    monkeypatch.setenv("HULLFORGE_ARTIFACTS", str(body_model_dir.parent.parent))
    out = tmp_path / "cmu.png"
    bvh = SHARED / "mocap/cmu/mb_converted_from_amc/13_17.bvh"
    assert main(["render", "sheet", str(out), "--bvh", str(bvh), "--frame", "300", "--posing", "numpy",
                 "--width", "160", "--height", "120"]) == 0
    _check_sheet(out)


def test_sheet_numbers_are_checked_before_any_work(tmp_path, capsys):
    """--frame -1 used to render the last frame titled "frame -1"; --width 0 failed as a camera's focal length."""
    for argv, msg in ((["--frame", "-1"], "--frame -1: expected a frame number >= 0"),
                      (["--width", "0"], "--width 0: expected pixels in [16, 4096]"),
                      (["--height", "5000"], "--height 5000: expected pixels in [16, 4096]")):
        assert main(["render", "sheet", str(tmp_path / "x.png"), "--motion", "box", *argv]) == 2
        assert msg in capsys.readouterr().err and not (tmp_path / "x.png").exists()
