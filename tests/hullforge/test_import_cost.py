"""What a process pays in imports before it does any work: the CLI's parser and the pose API import no
heavy library at module level (scikit-learn's import alone is ~0.9 s CPU, numba's ~0.26 s; see
``bench/results/latency.json``, ``import_cpu_s``), so only a verb that needs one pays for it; and loading the
pose models and running a frame never imports scikit-learn (the predict-only models of
``models.estimators.predictors``)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from tests import shared_paths

DEFAULT_ROOT = shared_paths.REPO / "artifacts"

HEAVY = ("numpy", "scipy", "sklearn", "numba", "llvmlite", "joblib", "h5py", "PIL", "tqdm", "matplotlib")


def _imported_after(statement: str) -> list[str]:
    """Top-level packages of ``HEAVY`` in ``sys.modules`` of a fresh interpreter after ``statement``."""
    code = textwrap.dedent(f"""
        import json, sys
        {statement}
        print(json.dumps(sorted({{m.split(".")[0] for m in sys.modules}} & set({HEAVY!r}))))
    """)
    r = subprocess.run([sys.executable, "-c", code], cwd=shared_paths.REPO, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_cli_parser_imports_no_numeric_library():
    """``hullforge --help`` and a refused flag cost an interpreter's start-up, not numpy's or a model's."""
    assert _imported_after("import hullforge.cli, hullforge.pose_cli") == []


@pytest.mark.parametrize("statement", [
    "import models, models.pose.estimator, models.hull.silhouettes",
    "import models.store.serialize, models.store.checks, models.estimators.forest, models.estimators.compat",
    "import models.estimators.predictors, models.store.artifacts",
])
def test_pose_api_imports_neither_scikit_learn_nor_numba(statement):
    """scikit-learn comes with a model file's classes and numba with the first kernel a frame runs, never with
    the modules that load and run them."""
    got = _imported_after(statement)
    assert "numpy" in got
    assert not {"sklearn", "numba", "llvmlite", "joblib", "h5py", "tqdm", "matplotlib"} & set(got), got


#: One 4-view 320 x 240 frame of a standing figure (ellipsoids filled with points, projected): ``masks``, ``cams``.
_FRAME = """
import numpy as np
from models.hull.camera import intrinsics, look_at

rng = np.random.default_rng(0)
pts = []
for centre, radii in (((0, 0, 1.25), (0.17, 0.11, 0.30)), ((0, 0, 1.68), (0.10, 0.10, 0.12)),
                      ((0.09, 0, 0.48), (0.08, 0.08, 0.48)), ((-0.09, 0, 0.48), (0.08, 0.08, 0.48))):
    p = rng.uniform(-1, 1, (80_000, 3))
    pts.append(p[(p**2).sum(axis=1) <= 1] * radii + centre)
pts = np.concatenate(pts)
cams = [look_at((4 * np.cos(a), 4 * np.sin(a), 2.0), (0, 0, 1), K=intrinsics(280.0, 320, 240), size=(320, 240),
                name=f"C{i + 1}") for i, a in enumerate(np.arange(4) * np.pi / 2)]
masks = []
for c in cams:
    uv = np.round(c.project(pts)).astype(int)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < 320) & (uv[:, 1] >= 0) & (uv[:, 1] < 240)
    masks.append(np.zeros((240, 320), bool))
    masks[-1][uv[ok, 1], uv[ok, 0]] = True
"""
#: The default pose models loaded and run on that frame; its results saved, then what scikit-learn it imported.
_ESTIMATE = """
import sys
from models.pose.estimator import PoseEstimator

est = PoseEstimator.load(artifacts_root=sys.argv[1])
res = est.estimate(masks, cams)
np.savez(sys.argv[2], joints=res.joints, probabilities=res.probabilities, orientation=res.orientation)
print(sorted(m for m in sys.modules if m.split(".")[0] == "sklearn"
             or m.startswith(("scipy.stats", "scipy.spatial", "scipy.optimize", "scipy.ndimage"))))
"""


@pytest.fixture
def pose_models(request):
    """The trained default artifacts when `make train` made them, else the tiny dataset's models."""
    if (DEFAULT_ROOT / "parts_rf").is_dir():
        return DEFAULT_ROOT
    return request.getfixturevalue("tiny_trained").artifacts


def test_the_default_pose_models_load_and_estimate_without_scikit_learn_as_they_do_with_it(tmp_path, pose_models):
    """``PoseEstimator.load`` builds the predict-only models: neither scikit-learn nor ``scipy.stats`` (which it
    imports) comes with loading them or a frame, nor do ``scipy.spatial``, ``scipy.optimize`` or
    ``scipy.ndimage`` (0.1-0.2 s CPU each: the rotations, the subject's bone-length fit and the masks' distance
    transforms are numpy or compiled), and the frame's orientation, part probabilities and joints are bit for
    bit those of the scikit-learn objects of the same files."""
    import os

    from threadpoolctl import threadpool_info

    out = tmp_path / "light.npz"
    # the child's BLAS on as many threads as this process's: a thread count can change a product's last bits
    blas = [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
    env = {**os.environ, **({"OPENBLAS_NUM_THREADS": str(blas[0])} if blas else {})}
    r = subprocess.run([sys.executable, "-c", _FRAME + _ESTIMATE, str(pose_models), str(out)],
                       cwd=shared_paths.REPO, capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip().splitlines()[-1] == "[]", r.stdout[-2000:]

    import numpy as np

    from models.pose.estimator import PoseEstimator
    from models.store import artifacts

    frame: dict = {}
    exec(_FRAME, frame)                                  # the same masks and cameras, in this process
    light = PoseEstimator.load(artifacts_root=pose_models)
    full = PoseEstimator(artifacts.load("orientation_rvm", root=pose_models)[0],
                         artifacts.load("parts_rf", root=pose_models)[0], light.prior, runtime=light.settings)
    assert type(full.part_model).__name__ == "PartClassifier"
    res, got = full.estimate(frame["masks"], frame["cams"]), np.load(out)
    for key in ("orientation", "probabilities", "joints"):
        assert np.array_equal(getattr(res, key), got[key]), key
