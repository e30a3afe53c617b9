"""What a process pays in imports before it does any work: the CLI's parser and the pose API import no
heavy library at module level (scikit-learn's import alone is ~0.9 s CPU, numba's ~0.26 s; see
``bench/results/latency.json``, ``import_cpu_s``), so only a verb that needs one pays for it."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from tests import shared_paths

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
])
def test_pose_api_imports_neither_scikit_learn_nor_numba(statement):
    """scikit-learn comes with a model file's classes and numba with the first kernel a frame runs, never with
    the modules that load and run them."""
    got = _imported_after(statement)
    assert "numpy" in got
    assert not {"sklearn", "numba", "llvmlite", "joblib", "h5py", "tqdm", "matplotlib"} & set(got), got
