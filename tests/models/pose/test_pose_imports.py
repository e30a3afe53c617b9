"""``models`` (and ``models.pose.estimator``) import with bpy, pyrender, datagen and training made unimportable."""

from __future__ import annotations

import subprocess
import sys
import textwrap

from tests import shared_paths

ROOT = shared_paths.REPO


def test_models_pose_imports_without_heavy_or_upstream_packages():
    code = textwrap.dedent("""
        import sys

        BLOCKED = ("bpy", "pyrender", "datagen", "training", "dask", "OpenGL")

        class Block:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ImportError(f"blocked import of {name}")
                return None

        sys.meta_path.insert(0, Block())
        import models, models.pose.estimator, models.fit.meanshift  # noqa: E401,F401
        import models.fit.skeleton_fit, models.hull.silhouettes  # noqa: E401,F401
        bad = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
        assert not bad, bad
        print("ok")
    """)
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().endswith("ok")
