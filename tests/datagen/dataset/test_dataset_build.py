"""End to end on the tiny config: build, inspect/show, resume after SIGKILL, corrupt shards, Dask.

Every variant must give the same bytes as one uninterrupted local run: shards, manifest and dataset.h5.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from datagen.dataset.config import CONFIG_DIR, load_config
from tests import shared_paths

pytestmark = [pytest.mark.slow, pytest.mark.blender]
REPO = shared_paths.REPO


def _files(folder: Path) -> dict[str, bytes]:
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and not p.name.startswith(".") and p.suffix in (".h5", ".json"):
            out[str(p.relative_to(folder))] = p.read_bytes()
    return out


def _manifest_sans_git(raw: bytes) -> dict:
    doc = json.loads(raw)
    doc["versions"].pop("git")  # others commit while the tests run; every other byte must agree
    return doc


def _assert_same(a: Path, b: Path):
    fa, fb = _files(a), _files(b)
    assert sorted(fa) == sorted(fb)
    ma, mb = fa.pop("manifest.json"), fb.pop("manifest.json")
    if json.loads(ma)["versions"]["git"] == json.loads(mb)["versions"]["git"]:
        assert ma == mb
    else:
        assert _manifest_sans_git(ma) == _manifest_sans_git(mb)
    diff = [k for k in fa if fa[k] != fb[k]]
    assert not diff, f"files differ: {diff}"


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory, body_model_dir):
    """The packaged tiny config pointed at the session's test body model."""
    path = tmp_path_factory.mktemp("cfg") / "tiny.toml"
    path.write_text(f'body_model = "{body_model_dir}"\n' + (CONFIG_DIR / "tiny.toml").read_text())
    return path


def _build_cmd(config, out, *extra):
    return [sys.executable, "-m", "hullforge", "datasets", "build", "--config", str(config), "--out", str(out),
            "--quiet", *extra]


@pytest.fixture(scope="module")
def reference(tiny_config, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "tiny"
    r = subprocess.run(_build_cmd(tiny_config, out), cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return out


def test_build_contents(reference, tiny_config):
    from datagen.dataset import manifest as mf
    from models.body.parts import N_PARTS
    from models.hull.camera import load_rig
    from models.offline import dataset_format as fmt
    from models.offline import shape_context_cache as sc_cache
    man = mf.read_manifest(reference)
    cfg = load_config(tiny_config)
    assert man["complete"] and man["id"] == cfg.dataset_id and man["config_sha256"] == cfg.sha256()
    assert man["config"] == cfg.to_dict() and man["config_origin"] == {"extends": [], "inherited": []}
    assert man["world"]["kind"] == "narrow" and man["world"]["extends"] == []
    for t in man["tasks"]:
        fmt.verify_shard(reference, t)  # raises if any differs from the manifest
    assert len(load_rig(reference / "rig.json")) == 4
    for k in ("train", "val", "test"):
        assert any(t["split"] == k for t in man["tasks"])
    with h5py.File(reference / "dataset.h5", "r") as f:
        F = f["frames/subject"].shape[0]
        assert F == sum(t["n_frames"] for t in man["tasks"])
        assert "samples/shape_context" not in f  # version 2: computed from the voxels when read
        assert f["samples/index"].shape == (F, 200)
        assert f["frames/voxel_offset_global"][-1] == f["voxels/ijk"].shape[0]
        assert f["voxels/label"][:].max() < N_PARTS
    with fmt.open_shard(reference, man["tasks"][0]) as h:
        assert h.attrs["format"] == fmt.SHARD_FORMAT
        sc = sc_cache.shape_contexts(h).astype(np.float64)
        assert sc.shape == (man["tasks"][0]["n_frames"], 200, 1600)
        assert np.allclose(sc.sum(axis=2), 1.0, atol=2e-2)
    with fmt.open_merged(reference, man) as f:
        d = fmt.read_frame(f, 1)
    assert np.array_equal(d["sample_label"], d["label"][d["sample_index"]])
    assert np.allclose(d["joints"][0], d["root"])
    # the hull surrounds the skeleton: every joint within 6 cm of some voxel centre
    gap = np.min(np.linalg.norm(d["centres"][None] - d["joints"][:, None], axis=2), axis=1)
    assert gap.max() < 0.06, gap
    # shard checks
    with h5py.File(reference / man["tasks"][0]["file"], "r") as f:
        assert f.attrs["format"] == "hullforge-shard/2"
        assert "extrinsic xyz" in f.attrs["orientation_convention"]
        assert f["frames/root"].attrs["units"] == "metres, world"


def test_inspect_and_show(reference, tmp_path):
    from hullforge.cli import main

    assert main(["dataset", "inspect", str(reference)]) == 0
    from datagen.preview.dataset_view import inspect_dataset

    info = inspect_dataset(reference)
    assert info["frames"] > 0 and info["voxels_per_frame"]["min"] > 100
    assert info["world"]["kind"] == "narrow"
    assert "\n  world: narrow (extends none; 0 of 13 world keys from the base): mirror off" in info["text"]
    assert abs(sum(info["label_fraction"].values()) - 1) < 1e-2
    png = tmp_path / "f.png"
    assert main(["dataset", "show", str(reference), "--frame", "2", "--out", str(png)]) == 0
    from PIL import Image

    with Image.open(png) as im:
        assert im.width > 200 and im.height > 300


def test_resume_after_sigkill(reference, tiny_config, tmp_path):
    out = tmp_path / "tiny"
    proc = subprocess.Popen(_build_cmd(tiny_config, out), cwd=REPO, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    try:
        while time.time() < deadline and not list((out / "shards").glob("*.h5")):
            assert proc.poll() is None, "build finished or failed before the first shard"
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the CLI and its worker processes
        proc.wait()
    n_total = len(list((reference / "shards").glob("*.h5")))
    n_done = len(list((out / "shards").glob("*.h5")))
    assert 1 <= n_done < n_total, "the kill came too late to test anything"
    r = subprocess.run(_build_cmd(tiny_config, out), cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert '"skipped": ' in r.stdout
    _assert_same(reference, out)


def test_corrupt_truncated_missing_shards_regenerated(reference, tiny_config, tmp_path):
    from datagen.dataset.build import build

    out = tmp_path / "tiny"
    shutil.copytree(reference, out)
    shards = sorted((out / "shards").glob("*.h5"))
    data = bytearray(shards[0].read_bytes())
    data[len(data) // 2] ^= 0xFF
    shards[0].write_bytes(bytes(data))                       # corrupt
    shards[1].write_bytes(shards[1].read_bytes()[:1000])     # truncated
    shards[2].unlink()                                       # missing
    summary = build(load_config(tiny_config), out=out, workers=1, progress=False)
    assert summary["generated"] == 3 and summary["skipped"] == len(shards) - 3
    _assert_same(reference, out)


def test_dask_local_cluster_same_bytes(reference, tiny_config, tmp_path):
    """The project's own LocalCluster path (models.offline.cluster: loopback, free ports, waits for its workers),
    and a scheduler given by address, both give the local run's bytes."""
    distributed = pytest.importorskip("distributed")
    from datagen.dataset.build import build
    from models.offline.cluster import dask_client

    out = tmp_path / "tiny"
    summary = build(load_config(tiny_config), out=out, backend="dask", workers=2, progress=False)
    assert summary["generated"] == summary["tasks"]
    _assert_same(reference, out)
    out2 = tmp_path / "tiny2"
    with dask_client(None, 2) as client:
        assert isinstance(client, distributed.Client)
        summary = build(load_config(tiny_config), out=out2, backend="dask", scheduler=client.scheduler.address,
                        progress=False)
    assert summary["generated"] == summary["tasks"]
    _assert_same(reference, out2)


def test_recycled_workers_and_slices_give_the_same_bytes(tiny_config, tmp_path):
    """Workers replaced after every group (tasks_per_worker = 1) give the in-process bytes; a
    ``max_tasks`` slice builds only the first shards in plan order, and resuming completes it."""
    import dataclasses

    from datagen.dataset import manifest as mf
    from datagen.dataset.build import build

    cfg = load_config(tiny_config)
    cfg = dataclasses.replace(cfg, jobs=dataclasses.replace(cfg.jobs, tasks_per_worker=1))
    one = build(cfg, out=tmp_path / "one", workers=1, progress=False)
    part = build(cfg, out=tmp_path / "two", workers=2, progress=False, max_tasks=5)
    assert part["generated"] == 5 and not mf.read_manifest(tmp_path / "two")["complete"]
    built = [t["key"] for t in mf.read_manifest(tmp_path / "two")["tasks"] if t["sha256"]]
    assert built == [t["key"] for t in mf.read_manifest(tmp_path / "one")["tasks"][:5]]
    rest = build(cfg, out=tmp_path / "two", workers=2, progress=False)
    assert rest["generated"] == one["tasks"] - 5 and rest["skipped"] == 5
    _assert_same(tmp_path / "one", tmp_path / "two")


def test_resume_refuses_another_body_model(reference, tiny_config, tmp_path):
    from datagen.dataset.build import build

    out = tmp_path / "tiny"
    shutil.copytree(reference, out)
    doc = json.loads((out / "manifest.json").read_text())
    doc["versions"]["body_model_sha256"] = "0" * 64
    (out / "manifest.json").write_text(json.dumps(doc))
    before = {p.name: p.read_bytes() for p in (out / "shards").glob("*.h5")}
    with pytest.raises(ValueError, match="another --out"):
        build(load_config(tiny_config), out=out, workers=1, progress=False)
    assert {p.name: p.read_bytes() for p in (out / "shards").glob("*.h5")} == before  # nothing touched


def test_inspect_names_every_bad_shard_and_show_refuses(reference, tmp_path, capsys):
    from hullforge.cli import main

    out = tmp_path / "tiny"
    shutil.copytree(reference, out)
    shards = sorted((out / "shards").glob("*.h5"))
    data = bytearray(shards[0].read_bytes())
    data[len(data) // 3] ^= 0x01
    shards[0].write_bytes(bytes(data))                       # one bit flipped
    shards[1].write_bytes(shards[1].read_bytes()[:1000])     # truncated
    shards[2].unlink()                                       # deleted
    for fast in ([], ["--fast"]):
        capsys.readouterr()
        assert main(["dataset", "inspect", str(out), *fast]) == 1
        text = capsys.readouterr().out
        assert f"3 of {len(shards)} shards bad" in text
        assert f"{shards[0].name}: sha256" in text
        assert f"{shards[1].name}: 1000 bytes" in text
        assert f"{shards[2].name}: missing" in text
        assert "Traceback" not in text
    # dataset.h5 would read the deleted shard's frames as zeros: show reads the verified shard instead
    man = json.loads((out / "manifest.json").read_text())
    first = sum(t["n_frames"] for t in man["tasks"][:[t["file"] for t in man["tasks"]].index(
        f"shards/{shards[2].name}")])
    assert main(["dataset", "show", str(out), "--frame", str(first), "--out", str(tmp_path / "x.png")]) == 2
    assert f"{shards[2].name}: missing" in capsys.readouterr().err
    from models.offline import dataset_format as fmt

    with pytest.raises(fmt.ShardError, match="missing|sha256|bytes"):
        fmt.open_merged(out, man)


def _session(sid: int) -> set[int]:
    """Live (not zombie) processes of session ``sid``. A process may exit between listing /proc and
    reading its entry: it is then simply not live, never an error."""
    out = set()
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if fields[0] != "Z" and int(fields[3]) == sid:
            out.add(int(d.name))
    return out


def test_workers_exit_when_the_build_is_killed(tiny_config, tmp_path):
    """SIGKILL only the build process: its pool workers notice (watchdog on getppid) and exit.

    The build runs in a session of its own, so every worker it started is found after the kill by its
    session id, wherever it was reparented: the test never has to catch a worker's /proc entry before
    it exits."""
    out = tmp_path / "tiny"
    proc = subprocess.Popen(_build_cmd(tiny_config, out), cwd=REPO, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 300
        while time.time() < deadline and len(_session(proc.pid) - {proc.pid}) < 2:
            assert proc.poll() is None, "build finished before its workers were seen"
            time.sleep(0.05)
        assert len(_session(proc.pid) - {proc.pid}) >= 2, "the build started no workers"
        time.sleep(1.0)  # let them start working (the kill may also land before a worker started)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        deadline = time.time() + 30
        while time.time() < deadline and _session(proc.pid):
            time.sleep(0.1)
        assert not _session(proc.pid), "workers outlived their build"
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def test_concurrent_builds_into_one_folder_never_mix(reference, tiny_config, tmp_path):
    """A second build (another config) into a folder being built refuses, naming the holder; the first
    finishes with exactly its own bytes."""
    other = tmp_path / "tiny_seed8.toml"
    other.write_text(tiny_config.read_text().replace("seed = 7", "seed = 8"))
    assert load_config(other).sha256() != load_config(tiny_config).sha256()
    out = tmp_path / "tiny"
    first = subprocess.Popen(_build_cmd(tiny_config, out), cwd=REPO, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while time.time() < deadline and not ((out / ".lock").exists() and (out / ".lock").read_text().strip()):
        assert first.poll() is None, "first build ended before it took the lock"
        time.sleep(0.01)
    second = subprocess.run(_build_cmd(other, out), cwd=REPO, capture_output=True, text=True, timeout=600)
    assert second.returncode != 0
    assert f"locked by pid {first.pid}" in second.stderr, second.stderr[-2000:]
    _, err = first.communicate(timeout=600)
    assert first.returncode == 0, err[-3000:]
    _assert_same(reference, out)
    # afterwards (lock free) the other config is still refused: the folder holds another dataset
    third = subprocess.run(_build_cmd(other, out), cwd=REPO, capture_output=True, text=True, timeout=600)
    assert third.returncode != 0 and "config changed" in third.stderr
    _assert_same(reference, out)
