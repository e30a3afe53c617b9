"""``hullforge models pack / unpack``: a bundle round-trips into a root that ``PoseEstimator.load`` reads with
only the runtime dependencies; every hostile or damaged member is refused and nothing is written."""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import numpy as np
import pytest

from hullforge.cli import main
from models.offline.bundle import MANIFEST, BundleError, pack, unpack
from models.store import artifacts
from models.store.files import sha256_file
from tests import shared_paths

REPO = shared_paths.REPO


@pytest.fixture(scope="module")
def store(tmp_path_factory, body_model_dir):
    """An artifacts root with a body model, small trained models and a pose_runtime, like after training."""
    from models.estimators.orientation import OrientationRegressor
    from models.estimators.part_classifier import PartClassifier
    from models.pose.estimator import PoseSettings

    root = Path(body_model_dir).parent.parent
    rng = np.random.default_rng(0)
    means = rng.gamma(0.5, 1.0, (31, 1600))
    y = rng.integers(0, 31, 600)
    X = (means[y] + 0.5 * rng.standard_normal((600, 1600))).astype(np.float32)
    artifacts.save(PartClassifier(rf_params={"n_estimators": 8}, n_jobs=1).fit(X, y), "parts_rf", root)
    ang = np.stack([rng.normal(0, 0.1, 200), rng.normal(0, 0.1, 200), rng.uniform(-3, 3, 200)], 1)
    C = np.abs(np.concatenate([np.sin(ang), np.cos(ang)], 1) @ rng.normal(size=(6, 400)))
    artifacts.save(OrientationRegressor(kind="rvm").fit(C, ang), "orientation_rvm", root)
    artifacts.save(PoseSettings().to_dict(), "pose_runtime", root)
    return root, X[:50], C[:20]


def test_pack_unpack_roundtrip_loads_with_runtime_dependencies_only(store, tmp_path):
    root, X, C = store
    res = pack(tmp_path / "models.tar", None, root)
    assert {a["name"] for a in res["artifacts"]} == {"body_pca", "parts_rf", "orientation_rvm", "pose_runtime"}
    assert pack(tmp_path / "again.tar", None, root)["sha256"] == res["sha256"]       # same versions, same bytes
    target = tmp_path / "elsewhere"
    rows = unpack(tmp_path / "models.tar", target, sha256=res["sha256"])
    assert {r["status"] for r in rows} == {"added"}
    assert {r["status"] for r in unpack(tmp_path / "models.tar", target)} == {"present"}     # idempotent
    assert not [p for p in target.iterdir() if p.name.startswith(".")]                     # no temp left
    for a in res["artifacts"]:
        rel = Path(a["name"], a["version"])
        for f in a["files"]:
            assert sha256_file(target / rel / f) == sha256_file(root / rel / f)

    part, _ = artifacts.load("parts_rf", root=root)
    ori, _ = artifacts.load("orientation_rvm", root=root)
    np.save(tmp_path / "X.npy", X)
    np.save(tmp_path / "C.npy", C)
    code = f"""
import sys, importlib.abc
BLOCK = {{"training", "datagen", "hullforge", "bpy", "pyrender", "matplotlib", "dask", "distributed", "trimesh"}}
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCK:
            raise ImportError("blocked: " + name)
sys.meta_path.insert(0, Block())
import numpy as np
from models.pose.estimator import PoseEstimator
from models.hull.voxels import VoxelGrid
est = PoseEstimator.load(artifacts_root={str(target)!r})
np.save({str(tmp_path / "p.npy")!r}, est.part_model.predict_proba(np.load({str(tmp_path / "X.npy")!r})))
np.save({str(tmp_path / "o.npy")!r}, est.orientation_model.predict(np.load({str(tmp_path / "C.npy")!r})))
ijk = np.stack(np.meshgrid(np.arange(12), np.arange(8), np.arange(60), indexing="ij"), -1).reshape(-1, 3)
res = est.estimate_hull(VoxelGrid(np.array([-0.18, -0.12, 0.0]), 0.03, ijk.astype(np.int32)))
assert res.joints.shape == (17, 3) and np.isfinite(res.joints).all()
print("ok", sorted(m for m in sys.modules if m.split(".")[0] in BLOCK))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "PYTHONPATH": str(REPO), "HULLFORGE_ARTIFACTS": str(tmp_path / "none")})
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip() == "ok []"
    np.testing.assert_array_equal(np.load(tmp_path / "p.npy"), part.predict_proba(X))
    # The RBF kernel and PCA inverse run through BLAS, whose summation order depends on its thread count
    # (another process may get other threads than this one): equal to a few ulp, not bit for bit.
    np.testing.assert_allclose(np.load(tmp_path / "o.npy"), ori.predict(C), rtol=1e-12, atol=1e-15)


def test_cli_pack_chosen_versions_and_unpack(store, tmp_path, capsys):
    root, _, _ = store
    out = tmp_path / "b.tar"
    assert main(["models", "pack", str(out), "parts_rf", "orientation_rvm:v0001", "--artifacts", str(root)]) == 0
    text = capsys.readouterr().out
    digest = sha256_file(out)
    assert f"sha256 {digest}" in text and "parts_rf  v0001" in text
    assert main(["models", "unpack", str(out), "--artifacts", str(tmp_path / "t"), "--sha256", digest]) == 0
    assert "parts_rf  v0001  added" in capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "t").iterdir()) == ["orientation_rvm", "parts_rf"]
    # the artifact names may also follow the option (argparse alone refused them there)
    assert main(["models", "pack", str(tmp_path / "c.tar"), "--artifacts", str(root), "parts_rf"]) == 0
    text = capsys.readouterr().out
    assert "parts_rf  v0001" in text and "orientation_rvm" not in text
    with pytest.raises(SystemExit):
        main(["models", "pack", str(tmp_path / "d.tar"), "--artifacts", str(root), "parts_rf", "--bogus"])
    assert not (tmp_path / "d.tar").exists()


# ------------------------------------------------------------------ hostile bundles
def _bundle_members(path: Path) -> list[tuple[tarfile.TarInfo, bytes | None]]:
    with tarfile.open(path) as tf:
        return [(m, tf.extractfile(m).read() if m.isfile() else None) for m in tf.getmembers()]


def _write(path: Path, members) -> Path:
    with tarfile.open(path, "w") as tf:
        for info, data in members:
            info = tarfile.TarInfo(info.name) if isinstance(info, str) else info
            if data is not None:
                info.size = len(data)
            tf.addfile(info, None if data is None else io.BytesIO(data))
    return path


@pytest.fixture
def good(store, tmp_path):
    root, _, _ = store
    return pack(tmp_path / "good.tar", ["pose_runtime"], root), tmp_path


def _manifest_plus(members, extra_file: str, data: bytes):
    """Members with the manifest rewritten to also list ``extra_file`` (so only the path rule can refuse it)."""
    out = []
    for info, d in members:
        if info.name == MANIFEST:
            man = json.loads(d)
            man["artifacts"][0]["files"][extra_file] = __import__("hashlib").sha256(data).hexdigest()
            d = json.dumps(man).encode()
        out.append((info, d))
    return out


def _sizeless(members):
    """Members with the manifest's per-file sizes dropped (as a bundle packed without them)."""
    out = []
    for info, d in members:
        if info.name == MANIFEST:
            man = json.loads(d)
            for a in man["artifacts"]:
                a.pop("bytes", None)
            d = json.dumps(man).encode()
        out.append((info, d))
    return out


def _special(name, type_, linkname=""):
    info = tarfile.TarInfo(name)
    info.type, info.linkname = type_, linkname
    return info, None


@pytest.mark.parametrize("case", ["absolute", "dotdot", "symlink", "hardlink", "device", "fifo", "unlisted",
                                  "nested", "bad_name"])
def test_unsafe_member_is_refused(good, case):
    res, tmp = good
    a = res["artifacts"][0]
    base = f"{a['name']}/{a['version']}"
    members = _bundle_members(Path(res["path"]))
    victim = tmp / "victim.txt"
    extra = {
        "absolute": ((str(victim), b"owned"), "absolute"),
        "dotdot": ((f"{base}/../../../victim.txt", b"owned"), "'..'"),
        "symlink": (_special(f"{base}/model.npz.link", tarfile.SYMTYPE, str(victim)), "symbolic link"),
        "hardlink": (_special(f"{base}/hard", tarfile.LNKTYPE, "/etc/passwd"), "hard link"),
        "device": (_special(f"{base}/dev", tarfile.CHRTYPE), "device"),
        "fifo": (_special(f"{base}/fifo", tarfile.FIFOTYPE), "FIFO"),
        "unlisted": ((f"{base}/extra.bin", b"x"), "not listed"),
        "nested": ((f"{base}/sub/x.npz", b"x"), "expected NAME/vNNNN/FILE"),
        "bad_name": (("..hidden/v0001/card.json", b"x"), "name"),
    }
    (member, data), msg = extra[case]
    info = tarfile.TarInfo(member) if isinstance(member, str) else member
    hostile = _write(tmp / f"{case}.tar", members + [(info, data)])
    target = tmp / "target"
    with pytest.raises(BundleError, match=msg):
        unpack(hostile, target)
    assert not victim.exists()
    assert not target.exists() or list(target.iterdir()) == []      # nothing unpacked, no temp left


def test_member_listed_in_manifest_still_needs_a_safe_path(good):
    res, tmp = good
    members = _bundle_members(Path(res["path"]))
    hostile = _write(tmp / "m.tar", _manifest_plus(members, "../../escape", b"owned") +
                     [(tarfile.TarInfo("pose_runtime/v0001/../../escape"), b"owned")])
    with pytest.raises(BundleError, match="'..'"):
        unpack(hostile, tmp / "target")
    assert not (tmp / "escape").exists()


def test_damaged_member_card_mismatch_and_pin(good):
    res, tmp = good
    members = _bundle_members(Path(res["path"]))
    # one flipped byte in the model file: its sha256 no longer matches the manifest
    flipped = [(i, (d[:100] + bytes([d[100] ^ 1]) + d[101:]) if i.name.endswith(".npz") else d) for i, d in members]
    with pytest.raises(BundleError, match="sha256"):
        unpack(_write(tmp / "flip.tar", flipped), tmp / "t1")
    # manifest and member agree but the card says another hash (a card/model pair that never existed)
    def edit(i, d):
        if i.name.endswith("card.json"):
            card = json.loads(d)
            card["sha256"] = "0" * 64
            return json.dumps(card).encode()
        return d
    edited = _sizeless([(i, edit(i, d)) for i, d in members])     # sizes agree too: only the card check is left
    card_sha = __import__("hashlib").sha256(next(d for i, d in edited if i.name.endswith("card.json"))).hexdigest()
    edited = [(i, d if i.name != MANIFEST else d.replace(
        json.loads(d)["artifacts"][0]["files"]["card.json"].encode(), card_sha.encode())) for i, d in edited]
    with pytest.raises(BundleError, match="differs from its card"):
        unpack(_write(tmp / "card.tar", edited), tmp / "t2")
    with pytest.raises(BundleError, match="is not the expected"):
        unpack(res["path"], tmp / "t3", sha256="0" * 64)
    missing = [(i, d) for i, d in members if not i.name.endswith(".npz")]
    with pytest.raises(BundleError, match="missing"):
        unpack(_write(tmp / "missing.tar", missing), tmp / "t4")
    with pytest.raises(BundleError, match="not a hullforge model bundle"):
        unpack(_write(tmp / "nomanifest.tar", [(i, d) for i, d in members if i.name != MANIFEST]), tmp / "t5")
    (tmp / "junk.tar").write_bytes(b"not a tar at all" * 100)
    with pytest.raises(BundleError, match="not a readable tar"):
        unpack(tmp / "junk.tar", tmp / "t6")
    for t in ("t1", "t2", "t3", "t4", "t5", "t6"):
        assert not (tmp / t).exists() or list((tmp / t).iterdir()) == []


def test_pickle_artifact_is_neither_packed_nor_unpacked(good):
    res, tmp = good
    members = _bundle_members(Path(res["path"]))
    import pickle

    data = pickle.dumps({"a": 1})
    sha = __import__("hashlib").sha256(data).hexdigest()
    out = []
    for i, d in members:
        if i.name.endswith(".npz"):
            i, d = tarfile.TarInfo(i.name.replace("model.npz", "model.joblib")), data
        elif i.name.endswith("card.json"):
            card = json.loads(d)
            card.update(model_file="model.joblib", sha256=sha)
            d = json.dumps(card).encode()
        out.append((i, d))
    man = json.loads(out[0][1])
    man["artifacts"][0].pop("bytes")
    f = man["artifacts"][0]["files"]
    f.pop("model.npz")
    f["model.joblib"] = sha
    f["card.json"] = __import__("hashlib").sha256(next(d for i, d in out if i.name.endswith("card.json"))).hexdigest()
    out[0] = (out[0][0], json.dumps(man).encode())
    with pytest.raises(BundleError, match="pickles are never unpacked"):
        unpack(_write(tmp / "pickle.tar", out), tmp / "t")


def test_conflicting_version_is_refused_and_nothing_moves(good, store):
    res, tmp = good
    target = tmp / "target"
    artifacts.save({"other": 1}, "pose_runtime", target)                 # v0001 with other bytes
    before = sha256_file(target / "pose_runtime" / "v0001" / "model.npz")
    with pytest.raises(BundleError, match="already exists with other content"):
        unpack(res["path"], target)
    assert sha256_file(target / "pose_runtime" / "v0001" / "model.npz") == before
    assert sorted(p.name for p in target.iterdir()) == ["pose_runtime"]
    shutil.rmtree(target)
    # a target name folder that is a symlink out of the root
    target.mkdir()
    (tmp / "outside").mkdir()
    (target / "pose_runtime").symlink_to(tmp / "outside")
    with pytest.raises(artifacts.ArtifactUnsafeError):
        unpack(res["path"], target)
    assert list((tmp / "outside").iterdir()) == []


def test_deeply_nested_manifest_is_a_bundle_error(good):
    res, tmp = good
    members = [(i, ("[" * 100_000 + "]" * 100_000).encode() if i.name == MANIFEST else d)
               for i, d in _bundle_members(Path(res["path"]))]
    with pytest.raises(BundleError, match=f"{MANIFEST} is not JSON"):
        unpack(_write(tmp / "deep.tar", members), tmp / "root")
    assert not (tmp / "root" / "pose_runtime").exists()


def test_a_file_where_a_version_folder_goes_is_a_conflict(good):
    res, tmp = good
    (tmp / "root" / "pose_runtime").mkdir(parents=True)
    (tmp / "root" / "pose_runtime" / res["artifacts"][0]["version"]).write_text("not a folder")
    with pytest.raises(BundleError, match="already exists with other content; nothing was unpacked"):
        unpack(res["path"], tmp / "root")


def test_packing_onto_one_of_the_packed_files_is_refused(store, tmp_path):
    root, _, _ = store
    model_path, _ = artifacts.locate("pose_runtime", root=root)
    before = model_path.read_bytes()
    with pytest.raises(BundleError, match="bundle .*model.npz: that is an input"):
        pack(model_path, ["pose_runtime"], root)
    assert model_path.read_bytes() == before


# ------------------------------------------------------------------ size tricks and small rules
def _sparse_member(name: str, realsize: int) -> tuple[tarfile.TarInfo, bytes]:
    """A PAX "GNU sparse 1.0" member: tar type '0', a 1 KB body that tarfile expands to ``realsize``."""
    info = tarfile.TarInfo("GNUSparseFile.0/model.npz")
    info.pax_headers = {"GNU.sparse.major": "1", "GNU.sparse.minor": "0", "GNU.sparse.name": name,
                        "GNU.sparse.realsize": str(realsize)}
    data = f"1\n{realsize - 1}\n1\n".encode().ljust(512, b"\0") + b"x"
    info.size = len(data)
    return info, data


def _write_pax(path: Path, members) -> Path:
    with tarfile.open(path, "w", format=tarfile.PAX_FORMAT) as tf:
        for info, data in members:
            tf.addfile(info, io.BytesIO(data))
    return path


def test_sparse_and_pax_size_members_are_refused_before_anything_is_written(good):
    res, tmp = good
    members = _bundle_members(Path(res["path"]))
    model = next(i.name for i, _ in members if i.name.endswith(".npz"))
    sparse = _write_pax(tmp / "sparse.tar", [_sparse_member(model, 10**9) if i.name == model else (i, d)
                                             for i, d in members])
    with tarfile.open(sparse) as tf:           # what the member filter sees: a regular file of 1 GB
        m = tf.getmember(model)
        assert (m.type, m.size) == (tarfile.REGTYPE, 10**9) and sparse.stat().st_size < 30_000
    with pytest.raises(BundleError, match=rf"member '{model}' is not a plain file \(PAX record\(s\) "
                                          r"\['GNU.sparse.major'"):
        unpack(sparse, tmp / "t1")
    assert not (tmp / "t1").exists()

    def pax_size(i, d):
        if i.name == model:
            i = tarfile.TarInfo(model)
            i.pax_headers = {"size": str(len(d))}
        i.size = len(d)
        return i, d

    with pytest.raises(BundleError, match=r"not a plain file \(PAX record\(s\) \['size'\]\)"):
        unpack(_write_pax(tmp / "paxsize.tar", [pax_size(i, d) for i, d in members]), tmp / "t2")
    assert not (tmp / "t2").exists()


def test_member_sizes_are_checked_against_the_manifest(good):
    res, tmp = good
    members = _bundle_members(Path(res["path"]))
    man = json.loads(members[0][1])
    a = man["artifacts"][0]
    assert a["bytes"] == {f: len(d) for i, d in members for f in a["files"] if i.name.endswith("/" + f)}
    a["bytes"]["model.npz"] -= 1
    edited = [(members[0][0], json.dumps(man).encode())] + members[1:]
    with pytest.raises(BundleError, match=r"member 'pose_runtime/v0001/model.npz' is \d+ bytes, "
                                          rf"{MANIFEST} says \d+"):
        unpack(_write(tmp / "size.tar", edited), tmp / "t")
    assert not (tmp / "t").exists() or list((tmp / "t").iterdir()) == []


def test_a_second_manifest_or_a_repeated_field_is_refused(good):
    res, tmp = good
    members = _bundle_members(Path(res["path"]))
    man = json.loads(members[0][1])
    other = dict(man, artifacts=[])
    with pytest.raises(BundleError, match=rf"member '{MANIFEST}' appears 2 times; expected once"):
        unpack(_write(tmp / "two.tar", members + [(tarfile.TarInfo(MANIFEST), json.dumps(other).encode())]),
               tmp / "t1")
    text = members[0][1].decode().replace('"format":', '"format": "x", "format":', 1)
    with pytest.raises(BundleError, match=r"field 'format' appears twice in one object"):
        unpack(_write(tmp / "dupkey.tar", [(members[0][0], text.encode())] + members[1:]), tmp / "t2")


@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
def test_pack_file_mode_follows_the_umask(store, tmp_path, mask):
    root, _, _ = store
    old = os.umask(mask)
    try:
        out = pack(tmp_path / "b.tar", ["pose_runtime"], root)["path"]
    finally:
        os.umask(old)
    assert os.stat(out).st_mode & 0o777 == 0o666 & ~mask
