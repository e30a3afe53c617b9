"""The public API: what ``import models`` exports and its type hints, PoseSettings' round trip and checks, and
every ```python block of docs/api.md and README.md run on a frame of the tiny dataset."""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import re
import tomllib
import typing
from collections.abc import Sequence
from pathlib import Path

import h5py
import numpy as np
import pytest

import models
from tests.shared_paths import REPO

ERRORS = ("HullforgeError", "RigError", "MaskError", "SettingsError", "ArtifactError", "ArtifactNotFoundError",
          "ArtifactIntegrityError", "ArtifactUnsafeError", "ArtifactFormatError")


# ------------------------------------------------------------------ fast: exports, hints, version, settings
def test_every_export_resolves_and_errors_derive_from_the_base():
    assert set(models.__all__) == set(models._WHERE) | {"__version__"}
    assert set(models.__all__) <= set(dir(models))
    for name in models.__all__:
        assert getattr(models, name) is not None, name
    for name in ERRORS:
        assert issubclass(getattr(models, name), models.HullforgeError), name
    assert issubclass(models.HullforgeError, ValueError)
    assert issubclass(models.ArtifactNotFoundError, FileNotFoundError)
    assert models.H36M_NAMES[0] == "pelvis" and len(models.H36M_NAMES) == 17
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        models.nothing  # noqa: B018


def test_the_api_carries_type_hints():
    hints = typing.get_type_hints(models.PoseEstimator.estimate)
    assert hints == {"silhouettes": Sequence[np.ndarray], "cameras": Sequence[models.Camera],
                     "orientation": np.ndarray | None, "return": models.PoseResult}
    assert typing.get_type_hints(models.PoseEstimator.load)["return"] is models.PoseEstimator
    assert typing.get_type_hints(models.PoseEstimator.reset) == {"return": type(None)}
    assert typing.get_type_hints(models.PoseEstimator.estimate_hull)["return"] is models.PoseResult
    assert (typing.get_type_hints(models.read_silhouettes)["return"]
            == tuple[list[np.ndarray], list[models.Camera], list[str]])
    assert typing.get_type_hints(models.load_rig)["return"] == list[models.Camera]
    assert typing.get_type_hints(models.read_mask)["return"] is np.ndarray
    assert typing.get_type_hints(models.load)["return"] == tuple[typing.Any, dict]
    assert typing.get_type_hints(models.PoseSettings.from_dict)["return"] is models.PoseSettings
    assert typing.get_type_hints(models.PoseSettings)["voxel_size"] is float
    assert (REPO / "models" / "py.typed").is_file()


def test_one_version_string():
    """pyproject.toml reads the version from models/__init__.py; nothing else in the code writes it."""
    project = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert "version" not in project["project"] and "version" in project["project"]["dynamic"]
    assert project["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "models.__version__"}
    assert "py.typed" in project["tool"]["setuptools"]["package-data"]["models"]
    assert re.fullmatch(r"\d+\.\d+\.\d+", models.__version__)
    import hullforge

    assert hullforge.__version__ == models.__version__ == importlib.metadata.version("hullforge")
    pattern = re.compile(r"""__version__\s*=|version\s*=\s*["']\d""")
    writers = [p for d in ("models", "datagen", "training", "hullforge") for p in (REPO / d).rglob("*.py")
               if pattern.search(p.read_text())]
    assert writers == [REPO / "models" / "__init__.py"], writers


def _stored_runtime() -> dict:
    """A pose_runtime dict as ``hullforge evaluate --save-runtime --yaw-hypotheses`` stores it, plus a key this
    version does not know."""
    rng = np.random.default_rng(0)
    return {"root_offset": [0.01, -0.02, 0.1], "bandwidths": rng.uniform(0.03, 0.1, 31).tolist(),
            "part_offsets": rng.uniform(-0.05, 0.05, (31, 3)).tolist(), "voxel_size": 0.03,
            "bounds": [[-2.0, -2.0, 0.0], [2.0, 2.0, 2.3]], "subject_frames": 10,
            "min_prob": rng.uniform(0, 0.3, 31).tolist(), "calibration_frames": 40, "calibration_split": "train",
            "calibration_dataset": "tiny-f5538d10b3a2", "yaw_hypotheses": True, "yaw_continuity": 0.25,
            "from_a_later_version": {"x": 1}}


def test_settings_round_trip_a_stored_dict_key_for_key():
    stored = _stored_runtime()
    s = models.PoseSettings.from_dict(stored)
    assert s.to_dict() == stored and list(s.to_dict()) == list(stored)        # same keys, same order
    assert json.dumps(s.to_dict()) == json.dumps(stored)
    assert models.PoseSettings.from_dict(s.to_dict()) == s
    assert s.bounds == ((-2.0, -2.0, 0.0), (2.0, 2.0, 2.3)) and s.extra == {"from_a_later_version": {"x": 1}}
    assert len(s.part_offsets) == 31 and all(len(p) == 3 for p in s.part_offsets)
    defaults = models.PoseSettings()
    assert list(defaults.to_dict()) == ["root_offset", "bandwidths", "part_offsets", "voxel_size", "bounds",
                                        "subject_frames"]
    assert models.PoseSettings.from_dict({"voxel_size": 0.03}) == dataclasses.replace(defaults, voxel_size=0.03)
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.voxel_size = 0.02  # type: ignore[misc]
    assert models.PoseSettings(root_offset=[0.1, 0, 0]).root_offset == (0.1, 0.0, 0.0)   # type: ignore[arg-type]


@pytest.mark.parametrize("key, value, expected", [
    ("voxel_size", 1e-9, "expected a number finite in [0.002, 0.2]"),
    ("bandwidths", [0.065] * 30, "expected (31,) finite"),
    ("subject_frames", True, "expected an integer in [1, 1000000]"),
    ("yaw_hypotheses", "yes", "expected true or false"),
    ("yaw_offsets_deg", [], "expected a non-empty list"),
    ("calibration_split", 3, "expected a string"),
])
def test_a_bad_setting_is_one_line_naming_the_field(key, value, expected):
    with pytest.raises(models.SettingsError) as exc:
        models.PoseSettings.from_dict({key: value}, "artifact pose_runtime v0003")
    msg = str(exc.value)
    assert msg.startswith(f"artifact pose_runtime v0003: field {key!r}: ") and expected in msg and "\n" not in msg
    with pytest.raises(models.SettingsError, match=f"PoseSettings: field {key!r}"):
        models.PoseSettings(**{key: value})
    with pytest.raises(models.SettingsError, match="expected a dict of runtime settings, got list"):
        models.PoseSettings.from_dict([1, 2])  # type: ignore[arg-type]


# ------------------------------------------------------------------ slow: the documented examples run
def _python_blocks(path: Path) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", path.read_text(), flags=re.S | re.M)


@pytest.fixture(scope="module")
def frame(tiny_trained, body_model, tmp_path_factory):
    """A test-split frame of the tiny dataset rendered to one PNG per camera (as ``hullforge pose`` reads
    them); its true joints."""
    from PIL import Image

    from datagen.render import make_renderer
    from models.body.skeleton import skin

    ds = tiny_trained.dataset
    manifest = json.loads((ds / "manifest.json").read_text())
    task = next(t for t in manifest["tasks"] if t["split"] == "test")
    with h5py.File(ds / task["file"], "r") as h:
        rot, root, shape, truth = (h[f"frames/{k}"][0].astype(np.float64) for k in ("rotations", "root", "shape",
                                                                                    "joints"))
    cams = models.load_rig(ds / "rig.json")
    heads, _ = body_model.bones(shape)
    verts = skin(body_model.vertices(shape), heads, body_model.weights_idx, body_model.weights_val, rot, root)
    folder = tmp_path_factory.mktemp("api_frame")
    for cam, m in zip(cams, make_renderer(manifest["config"].get("renderer", "blender")).render(
            verts, body_model.faces, cams), strict=True):
        Image.fromarray((np.asarray(m) * 255).astype(np.uint8)).save(folder / f"{cam.name}.png")
    return folder, truth


@pytest.mark.slow
@pytest.mark.parametrize("doc", ["docs/api.md", "README.md"])
def test_the_python_examples_run(doc, tiny_trained, frame, capsys, monkeypatch):
    """Each file's ```python blocks, in order in one namespace, with ARTIFACTS, FRAME_DIR and RIG_JSON defined
    (the convention docs/api.md states); they end with ``result``, a PoseResult of the rendered frame."""
    folder, truth = frame
    blocks = _python_blocks(REPO / doc)
    assert blocks, f"{doc} has no ```python block"
    assert all("models." in b for b in blocks)
    monkeypatch.chdir(folder)                      # a block that writes a file writes it here
    monkeypatch.delenv("HULLFORGE_ARTIFACTS", raising=False)
    ns = {"ARTIFACTS": str(tiny_trained.artifacts), "FRAME_DIR": str(folder),
          "RIG_JSON": str(tiny_trained.dataset / "rig.json"), "__name__": "__doc_example__"}
    for k, block in enumerate(blocks):
        try:
            exec(compile(block, f"{doc}:python block {k + 1}", "exec"), ns)
        except Exception as exc:                    # noqa: BLE001 -- name the block that failed
            pytest.fail(f"{doc}, python block {k + 1} raised {type(exc).__name__}: {exc}\n{block}")
    result = ns["result"]
    assert isinstance(result, models.PoseResult) and result.joints.shape == (17, 3)
    assert np.linalg.norm(result.joints - truth, axis=1).mean() < 0.4   # tiny models: sanity, not accuracy
    out = capsys.readouterr().out
    assert out.strip(), "the examples print what they show"
    if doc == "docs/api.md":
        assert all(name in out for name in models.H36M_NAMES)
        assert "my settings: field 'voxel_size': expected a number finite in [0.002, 0.2], got 1e-09" in out
        assert "rig: rig file" in out and "artifact: " in out
