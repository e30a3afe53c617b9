"""``models unpack`` killed (SIGKILL) at seeded points of its file-system steps: once the next unpack
has run, either every version of the bundle is visible and loadable or none is, and no staging
folder is left."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from models.offline import bundle
from models.offline.bundle import pack, recover, unpack
from models.store import artifacts
from tests import shared_paths

KILLER = '''
import os, shutil, signal, sys
from models.offline import bundle
bundle_path, root, k = sys.argv[1], sys.argv[2], int(sys.argv[3])
count = [0]
def step(real):
    def wrapped(*a, **kw):
        count[0] += 1
        if count[0] == k:
            os.kill(os.getpid(), signal.SIGKILL)
        return real(*a, **kw)
    return wrapped
for mod, name in [(os, "rename"), (os, "replace"), (os, "fsync"), (os, "mkdir"), (os, "unlink"),
                  (shutil, "rmtree"), (bundle, "_copy_member")]:
    setattr(mod, name, step(getattr(mod, name)))
bundle.unpack(bundle_path, root)
print(count[0])
'''

VERSIONS = {("pose_runtime", "v0001"): {"a": list(range(1000))}, ("pose_runtime", "v0002"): {"b": 2},
            ("other_settings", "v0001"): {"c": 3}}


@pytest.fixture(scope="module")
def three_versions(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("kill")
    store = tmp / "store"
    for (name, _), obj in VERSIONS.items():
        artifacts.save(obj, name, store)
    res = pack(tmp / "b.tar", [f"{n}:{v}" for n, v in VERSIONS], store)
    (tmp / "killer.py").write_text(KILLER)
    return tmp, res


def _run(tmp, root, k: int) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(tmp / "killer.py"), str(tmp / "b.tar"), str(root), str(k)],
                          capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(shared_paths.REPO)})


def _visible(root) -> set:
    return {(r["name"], r["version"]) for r in artifacts.list_artifacts(root)}


def test_killed_unpack_is_all_or_nothing_after_the_next_run(three_versions, tmp_path):
    tmp, res = three_versions
    full = _run(tmp, tmp_path / "count", 0)
    assert full.returncode == 0, full.stderr[-2000:]
    total = int(full.stdout.strip())
    assert _visible(tmp_path / "count") == set(VERSIONS)
    rng = np.random.default_rng(23)
    points = sorted(set(rng.choice(np.arange(1, total + 1), 6, replace=False).tolist())
                    | set(range(total - 5, total + 1)))        # and every step of publishing
    outcomes = set()
    for k in points:
        root = tmp_path / f"k{k}"
        out = _run(tmp, root, k)
        assert out.returncode == -9, (k, out.returncode, out.stderr[-2000:])
        seen = _visible(root) if root.exists() else set()
        committed = root.exists() and any((p / "commit.json").exists() for p in root.glob(".unpack-*"))
        assert seen in (set(), set(VERSIONS)) or committed, (k, seen)
        done = recover(root) if root.exists() else []
        seen = _visible(root) if root.exists() else set()
        assert seen in (set(), set(VERSIONS)), (k, seen, done)
        assert not list(root.glob(".unpack-*")) if root.exists() else True
        outcomes.add("all" if seen else "none")
        rows = unpack(tmp / "b.tar", root)
        assert {(r["name"], r["version"]) for r in rows} == set(VERSIONS)
        assert {r["status"] for r in rows} == ({"present"} if seen else {"added"})
        for (name, version), obj in VERSIONS.items():
            assert artifacts.load(name, version, root=root)[0] == obj
        assert not list(root.glob(".unpack-*"))
    assert outcomes == {"all", "none"}          # the points reach both sides of the commit


def test_a_stale_staging_folder_is_removed_and_a_live_one_kept(three_versions, tmp_path):
    tmp, res = three_versions
    root = tmp_path / "root"
    stale = root / ".unpack-old"                # left by a killed unpack before its commit record
    (stale / "pose_runtime" / "v0001").mkdir(parents=True)
    (stale / "pose_runtime" / "v0001" / "model.npz").write_bytes(b"\0" * 1000)
    live = root / ".unpack-live"
    live.mkdir()
    with bundle.folder_lock(live, "a running unpack"):
        unpack(tmp / "b.tar", root)
        assert not stale.exists() and live.is_dir()
    assert _visible(root) == set(VERSIONS)
