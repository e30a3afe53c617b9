"""``hullforge`` error handling: every project error is one ``hullforge: error:`` line and exit 2."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import hullforge.cli as cli
from models.hull.camera import save_rig
from models.offline.camera_rigs import default_rig
from tests import shared_paths

ROOT = shared_paths.REPO


def _run(monkeypatch, capsys, exc, argv=("body", "fetch")):
    def boom(args):
        if isinstance(exc, type) and issubclass(exc, BaseException) or isinstance(exc, BaseException):
            raise exc
        return exc(args)

    monkeypatch.setattr(cli, "_body_fetch", boom)
    code = cli.main(list(argv))
    return code, capsys.readouterr().err


def _artifact_error():
    from models.store.artifacts import ArtifactError

    return ArtifactError("model card parts_rf/v0001/card.json: sha256 mismatch")


def _h5py_key_error(tmp_path):
    import h5py

    p = tmp_path / "x.h5"
    with h5py.File(p, "w") as f:
        f["a"] = np.zeros(3)

    def verb(args):
        with h5py.File(p, "r") as f:
            return f["missing"][()]
    return verb


def _h5py_garbage(tmp_path):
    import h5py

    p = tmp_path / "bad.h5"
    p.write_bytes(b"\x89HDF\r\n\x1a\n" + os.urandom(512))
    return lambda args: h5py.File(p, "r")


@pytest.mark.parametrize("make", [
    lambda t: ValueError("dataset config x.toml: field 'seed': expected an integer"),
    lambda t: FileNotFoundError(2, "No such file or directory", "/nope/rig.json"),
    lambda t: PermissionError(13, "Permission denied", "/root/x"),
    lambda t: OverflowError("int too large to convert to float"),
    lambda t: RuntimeError("dataset tiny: no usable motion"),
    lambda t: MemoryError(),
    lambda t: ValueError("first line\nsecond line\n  third"),
    lambda t: _artifact_error(),
    _h5py_key_error,
    _h5py_garbage,
], ids=["value", "missing", "permission", "overflow", "runtime", "memory", "multiline", "artifact",
        "h5py_key", "h5py_garbage"])
def test_project_errors_are_one_line_exit_2(monkeypatch, capsys, tmp_path, make):
    code, err = _run(monkeypatch, capsys, make(tmp_path))
    assert code == 2, err
    assert err.startswith("hullforge: error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err and len(err) > len("hullforge: error: x\n")


def test_bug_is_one_line_exit_1_and_debug_shows_traceback(monkeypatch, capsys):
    code, err = _run(monkeypatch, capsys, TypeError("unsupported operand"))
    assert code == 1 and err.startswith("hullforge: internal error: TypeError: unsupported operand")
    assert err.count("\n") == 1 and "--debug" in err
    with pytest.raises(TypeError):
        _run(monkeypatch, capsys, TypeError("x"), argv=("--debug", "body", "fetch"))
    monkeypatch.setenv("HULLFORGE_DEBUG", "1")
    with pytest.raises(ValueError):
        _run(monkeypatch, capsys, ValueError("x"))


def test_keyboard_interrupt_exits_130(monkeypatch, capsys):
    code, err = _run(monkeypatch, capsys, KeyboardInterrupt())
    assert code == 130 and err == "hullforge: interrupted\n"


def test_verbosity_configures_logging_and_verb_quiet_still_parses(monkeypatch, capsys):
    seen = {}

    def verb(args):
        seen["level"] = logging.getLogger().level
        logging.getLogger("models.test").info("an info line")
        return 0

    for argv, level in ((("body", "fetch"), logging.WARNING), (("-v", "body", "fetch"), logging.INFO),
                        (("-vv", "body", "fetch"), logging.DEBUG), (("-q", "body", "fetch"), logging.ERROR)):
        assert _run(monkeypatch, capsys, verb, argv)[0] == 0
        assert seen["level"] == level, argv
    monkeypatch.setattr(cli, "_body_fetch", verb)
    cli.main(["-v", "body", "fetch"])
    assert "INFO models.test: an info line" in capsys.readouterr().err
    args = cli.build_parser().parse_args(["-q", "body", "build", "--quiet"])
    assert args.log_quiet and args.quiet                      # the verb's own --quiet (no progress bar)
    args = cli.build_parser().parse_args(["body", "build"])
    assert not args.log_quiet and not args.quiet


def _bad_rig(tmp_path, **cam_fields):
    p = save_rig(tmp_path / "rig.json", default_rig(160, 120, f=140.0))
    doc = json.loads(p.read_text())
    doc["cameras"][0].update(cam_fields)
    p.write_text(json.dumps(doc))
    return p


def test_pose_with_bad_rig_is_one_line_in_a_real_process(tmp_path):
    """End to end in a subprocess, as a user runs it: distortion 1e6 in the rig -> exit 2, one line."""
    from PIL import Image

    masks = tmp_path / "masks"
    masks.mkdir()
    for i in range(4):
        Image.fromarray(np.zeros((120, 160), np.uint8)).save(masks / f"C{i + 1}.png")
    rig = _bad_rig(tmp_path, dist=[1e6, 0, 0, 0, 0])
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("HULLFORGE_DEBUG", None)
    r = subprocess.run([sys.executable, "-m", "hullforge", "pose", "--silhouettes", str(masks), "--cameras",
                        str(rig), "--out", str(tmp_path / "out.json")], capture_output=True, text=True,
                       env=env, timeout=120, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith(f"hullforge: error: rig file {rig}: cameras[0]: Camera 'C1': field 'dist'"), r.stderr
    assert r.stderr.count("\n") == 1 and not (tmp_path / "out.json").exists()


def test_atomic_writes_use_the_umask_not_0600(tmp_path):
    from models.store.files import default_mode, write_bytes_atomic, write_json_atomic

    old = os.umask(0o022)
    try:
        a = write_json_atomic(tmp_path / "a.json", {"x": 1})
        b = write_bytes_atomic(tmp_path / "sub" / "b.bin", b"x")
        assert (a.stat().st_mode & 0o777, b.stat().st_mode & 0o777) == (0o644, 0o644)
        os.umask(0o027)
        assert default_mode() == 0o640 and default_mode(directory=True) == 0o750
        a.chmod(0o600)                        # a file the user locked down keeps its mode when replaced
        write_json_atomic(a, {"x": 2})
        assert a.stat().st_mode & 0o777 == 0o600 and json.loads(a.read_text()) == {"x": 2}
    finally:
        os.umask(old)


def _rig_and_masks(folder: Path):
    """A 64 x 48 default rig saved as ``folder/rig.json`` and one valid mask PNG per camera beside it."""
    from PIL import Image

    cams = default_rig(64, 48, f=50.0)
    rig = save_rig(folder / "rig.json", cams)
    for c in cams:
        m = np.zeros((48, 64), np.uint8)
        m[10:40, 25:40] = 255
        Image.fromarray(m).save(folder / f"{c.name}.png")
    return cams, rig


def test_pose_checks_chunk_and_seed_and_one_frame_uses_the_seed(monkeypatch, capsys, tmp_path):
    """--chunk 0 / --seed -1 are named before any model loads; --seed reaches the one-frame estimator (it
    used to be honoured only for sequences, so one frame silently ran with seed 0)."""
    from models.pose.estimator import PoseEstimator

    cams, rig = _rig_and_masks(tmp_path)
    seen = {}

    def fake_load(*a, **kw):
        seen.update(kw)
        raise ValueError("stop here")

    monkeypatch.setattr(PoseEstimator, "load", staticmethod(fake_load))
    base = ["pose", "--silhouettes", str(tmp_path), "--cameras", str(rig), "--out", str(tmp_path / "p.json")]
    for extra, msg in ((["--chunk", "0"], "--chunk: expected a number of frames >= 1, found 0"),
                       (["--seed", "-1"], "--seed: expected an integer in [0, 2**63), found -1"),
                       (["--seed", str(2**64)], "--seed: expected an integer in [0, 2**63)")):
        assert cli.main(base + extra) == 2
        assert msg in capsys.readouterr().err and not seen
    assert cli.main(base + ["--seed", "5"]) == 2 and "stop here" in capsys.readouterr().err
    assert seen["seed"] == 5


@pytest.mark.parametrize("argv, msg", [
    (["train", "--voxels-per-frame", "-5"], "--voxels-per-frame: expected a number of voxels >= 0"),
    (["train", "--seed", "-1"], "--seed: expected an integer in [0, 2**63), found -1"),
    (["train", "--workers", "0"], "--workers: expected a number of processes in [1, 256], found 0"),
    (["evaluate", "--max-frames", "0"], "--max-frames: expected a number of frames >= 1, found 0"),
    (["evaluate", "--max-frames", "-1"], "--max-frames: expected a number of frames >= 1, found -1"),
    (["evaluate", "--yaw-continuity", "nan"], "--yaw-continuity: expected a finite score per radian >= 0"),
    (["evaluate", "--yaw-continuity", "-2"], "--yaw-continuity: expected a finite score per radian >= 0"),
])
def test_train_and_evaluate_numbers_are_checked_before_any_work(capsys, tmp_path, argv, msg):
    """These used to run: --max-frames 0 / -1 scored one frame, a NaN continuity failed at the end writing
    the report ("Out of range float values are not JSON compliant"), a negative voxel cap was passed on."""
    code = cli.main([argv[0], "--dataset", str(tmp_path / "no-such-dataset"), *argv[1:]])
    err = capsys.readouterr().err
    assert code == 2 and msg in err and err.count("\n") == 1, err


def test_an_output_path_that_is_an_input_is_refused_and_the_input_kept(tmp_path, capsys):
    """Careless paths: ``pose --out rig.json`` (the rig), ``--png`` next to a mask named like the result, and
    ``rig import-calib --out calib.txt`` / ``--report`` = ``--out`` used to replace the input or the rig."""
    cams, rig = _rig_and_masks(tmp_path)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    pose = ["pose", "--silhouettes", str(tmp_path), "--cameras", str(rig), "--artifacts", str(tmp_path / "none")]
    calib = tmp_path / "calib.txt"
    calib.write_text("0\n")
    before["calib.txt"] = calib.read_bytes()
    for argv, msg in ((pose + ["--out", str(rig)], f"--out {rig}: that is an input"),
                      (pose + ["--out", str(tmp_path / f"{cams[0].name}.json"), "--png"], "--png "),
                      (["rig", "import-calib", str(calib), "--masks", str(tmp_path), "--out", str(calib)],
                       f"--out {calib}: that is an input"),
                      (["rig", "import-calib", str(calib), "--masks", str(tmp_path), "--out", str(tmp_path / "r.json"),
                        "--report", str(tmp_path / "r.json")], "the same file as --out")):
        assert cli.main(argv) == 2
        assert msg in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
