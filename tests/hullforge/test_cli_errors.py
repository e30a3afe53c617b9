"""``hullforge`` error handling: a project error (or an OS error on the user's path, a full disk) is one
``hullforge: error:`` line and exit 2; anything else is one ``internal error`` line and exit 1."""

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
from models.errors import HullforgeError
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


def _project_errors():
    """One instance of every project error class a verb can raise, each with a one-line message."""
    from datagen.dataset.config import ConfigError
    from datagen.mocap.retarget import RetargetError
    from models.fit.skeleton_fit import JointLimitsError
    from models.offline.folder_lock import FolderLockedError
    from models.store.artifacts import ArtifactNotFoundError

    return [ConfigError("x.toml", "seed", "a non-negative integer", -1), _artifact_error(),
            ArtifactNotFoundError("no artifact parts_rf under artifacts/"), JointLimitsError("limits.json: field 'x'"),
            RetargetError("walk.bvh: unknown naming scheme"), FolderLockedError("data/tiny: locked by pid 7"),
            HullforgeError("first line\nsecond line\n  third")]


@pytest.mark.parametrize("i", range(7))
def test_project_errors_are_one_line_exit_2(monkeypatch, capsys, i):
    exc = _project_errors()[i]
    code, err = _run(monkeypatch, capsys, exc)
    assert code == 2, err
    assert err.startswith("hullforge: error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err and len(err) > len("hullforge: error: x\n")
    if i == 6:
        assert err == "hullforge: error: first line; second line; third\n"


def _h5py_key_error(tmp_path):
    import h5py

    p = tmp_path / "x.h5"
    with h5py.File(p, "w") as f:
        f["a"] = np.zeros(3)

    def verb(args):
        with h5py.File(p, "r") as f:
            return f["missing"][()]
    return verb


@pytest.mark.parametrize("make, kind", [
    (lambda t: ValueError("dataset config x.toml: field 'seed': expected an integer"), "ValueError"),
    (lambda t: RuntimeError("dataset tiny: no usable motion"), "RuntimeError"),
    (lambda t: MemoryError(), "MemoryError"),
    (lambda t: OverflowError("int too large to convert to float"), "OverflowError"),
    (lambda t: ZeroDivisionError("division by zero"), "ZeroDivisionError"),
    (lambda t: KeyError("voxels/label"), "KeyError"),
    (lambda t: FileNotFoundError(2, "No such file or directory", "/usr/share/hullforge/limits.json"),
     "FileNotFoundError"),
    (lambda t: FileNotFoundError("a message, no path"), "FileNotFoundError"),
    (_h5py_key_error, "KeyError"),
], ids=["value", "runtime", "memory", "overflow", "zero", "key", "unnamed_path", "no_errno", "h5py_key"])
def test_library_and_builtin_errors_are_internal_exit_1(monkeypatch, capsys, tmp_path, make, kind):
    """Not a project error and not about a path the user named: the code (or a library) is wrong."""
    code, err = _run(monkeypatch, capsys, make(tmp_path))
    assert code == 1, err
    assert err.startswith(f"hullforge: internal error: {kind}: ") and err.count("\n") == 1, err
    assert err.endswith("(run with --debug for the traceback)\n") and "Traceback" not in err


def _raise(exc):
    def verb(args):
        raise exc
    return verb


@pytest.mark.parametrize("errno_, exc_type, where, code", [
    (2, FileNotFoundError, "named", 2),           # the path the user gave does not exist
    (2, FileNotFoundError, "inside", 2),          # a file the verb expects inside the user's folder
    (21, IsADirectoryError, "named", 2),
    (13, PermissionError, "named", 2),
    (13, PermissionError, "tempfile", 2),         # the atomic write's temp file beside the user's --out
    (13, PermissionError, "parent", 2),           # the folder the user's --out should go in
    (13, PermissionError, "elsewhere", 1),        # a path the program made up
    (28, OSError, "elsewhere", 2),                # disk full: wherever it happens, the user frees space
    (30, OSError, "elsewhere", 2),                # read-only filesystem
    (5, OSError, "named", 1),                     # EIO: the hardware or the code, not a flag to fix
])
def test_os_errors_on_the_users_paths_are_bad_input(monkeypatch, capsys, tmp_path, errno_, exc_type, where, code):
    out = tmp_path / "pics" / "parts.png"
    path = {"named": out, "inside": out / "card.json", "tempfile": out.parent / ".parts.png.k2j3.tmp",
            "parent": out.parent, "elsewhere": Path("/usr/lib/hullforge/data.bin")}[where]
    exc = exc_type(errno_, os.strerror(errno_), str(path))
    monkeypatch.setattr(cli, "_body_picture", _raise(exc))
    got = cli.main(["body", "picture", "--out", str(out)])
    err = capsys.readouterr().err
    assert got == code and err.count("\n") == 1, err
    if code == 2:
        assert err == f"hullforge: error: {path}: {os.strerror(errno_)}\n"
    else:
        assert err.startswith(f"hullforge: internal error: {exc_type.__name__}: ")


def test_bug_is_one_line_exit_1_and_debug_shows_traceback(monkeypatch, capsys):
    code, err = _run(monkeypatch, capsys, TypeError("unsupported operand"))
    assert code == 1 and err.startswith("hullforge: internal error: TypeError: unsupported operand")
    assert err.count("\n") == 1 and "--debug" in err
    code, err = _run(monkeypatch, capsys, TypeError("x"), argv=("--debug", "body", "fetch"))
    assert code == 1 and err.startswith("Traceback (most recent call last):") and 'raise exc' in err
    assert err.endswith("hullforge: internal error: TypeError: x (run with --debug for the traceback)\n")
    monkeypatch.setenv("HULLFORGE_DEBUG", "1")
    code, err = _run(monkeypatch, capsys, HullforgeError("bad flag"))
    assert code == 2 and "Traceback" in err and err.endswith("hullforge: error: bad flag\n")


def _tiny_config(tmp_path) -> Path:
    from datagen.dataset.config import CONFIG_DIR

    p = tmp_path / "mine.toml"
    p.write_text((CONFIG_DIR / "tiny.toml").read_text())
    return p


@pytest.mark.parametrize("patch, kind", [
    (("tomllib", "loads", ValueError("bug in the parser")), "ValueError: bug in the parser"),
    (("math", "isfinite", ZeroDivisionError("division by zero")), "ZeroDivisionError: division by zero"),
])
def test_a_library_failing_inside_a_real_verb_is_internal(monkeypatch, capsys, tmp_path, patch, kind):
    """A library function that raises (a bug, not the user's input) inside ``datasets build``: exit 1,
    one line; ``--debug`` shows where."""
    import importlib

    module, name, exc = patch

    def broken(*a, **kw):
        raise exc

    monkeypatch.setattr(importlib.import_module(module), name, broken)
    cfg = _tiny_config(tmp_path)
    argv = ["datasets", "build", "--config", str(cfg), "--out", str(tmp_path / "ds")]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err
    assert err == f"hullforge: internal error: {kind} (run with --debug for the traceback)\n"
    assert cli.main(["--debug", *argv]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "datagen/dataset/config.py" in err and not (tmp_path / "ds").exists()


def test_a_bad_config_in_a_real_verb_is_bad_input(capsys, tmp_path):
    cfg = _tiny_config(tmp_path)
    cfg.write_text(cfg.read_text().replace("seed = 7", "seed = -3"))
    argv = ["datasets", "build", "--config", str(cfg), "--out", str(tmp_path / "ds")]
    assert cli.main(argv) == 2
    assert capsys.readouterr().err == (f"hullforge: error: dataset config {cfg}: field 'seed': expected a "
                                       "non-negative integer, got -3\n")
    assert cli.main(["datasets", "build", "--config", str(tmp_path / "nope.toml")]) == 2
    assert capsys.readouterr().err == (f"hullforge: error: dataset config {tmp_path / 'nope.toml'}: field "
                                       "'<file>': expected an existing TOML file, got 'not found'\n")
    assert cli.main(["train", "--dataset", str(tmp_path / "nowhere")]) == 2
    assert f"--dataset {tmp_path / 'nowhere'}: no manifest.json there" in capsys.readouterr().err


def _project_modules() -> list[str]:
    names = []
    for pkg in ("models", "datagen", "training", "hullforge"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            if rel.name == "__main__":          # importing it runs the program
                continue
            names.append(".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts))
    return names


#: Public exception classes that are signals between two functions of the project, never an error a user
#: sees: each is caught by its one caller (the reason says where). A private one (``_Name``, e.g. a JSON
#: hook's duplicate-key signal) never leaves its module by the naming convention and is not listed.
SIGNALS = {"models.estimators.forest.LeafValuesNotCounts": "PartClassifier catches it and keeps scikit-learn's "
                                                           "own tree walk"}


def test_every_project_exception_derives_from_the_base():
    """Walk every module: an exception class defined in the project is a HullforgeError (warnings aside)."""
    import importlib
    import inspect

    seen, bad = set(), []
    for name in _project_modules():
        module = importlib.import_module(name)
        for obj_name, obj in vars(module).items():
            if not (inspect.isclass(obj) and issubclass(obj, Exception) and obj.__module__ == name):
                continue
            qual = f"{name}.{obj_name}"
            seen.add(qual)
            if issubclass(obj, Warning) or qual in SIGNALS or obj_name.startswith("_"):
                continue
            if not issubclass(obj, HullforgeError):
                bad.append(qual)
    assert not bad, f"not derived from models.errors.HullforgeError: {bad}"
    assert set(SIGNALS) <= seen
    assert {"datagen.dataset.config.ConfigError", "models.fit.skeleton_fit.JointLimitsError",
            "datagen.mocap.retarget.RetargetError", "models.offline.folder_lock.FolderLockedError",
            "models.store.artifacts.ArtifactNotFoundError", "datagen.body.assets.AssetError"} <= seen
    assert len(seen) >= 25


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
        raise HullforgeError("stop here")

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
    (["train", "--max-memory", "4XB"], "--max-memory: memory size '4XB': expected e.g. '4GB'"),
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
