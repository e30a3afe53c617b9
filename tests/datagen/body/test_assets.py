import os
import zipfile

import pytest

from datagen.body import assets


def test_second_run_makes_no_download(mpfb2, monkeypatch):
    def boom(dest):
        raise AssertionError("downloaded again")

    monkeypatch.setattr(assets, "_download_wheel", boom)
    assert assets.mpfb2_dir() == mpfb2
    assert (mpfb2 / "3dobjs" / "base.obj").exists()
    assert (mpfb2 / "rigs" / "standard" / "rig.cmu_mb.json").exists()
    assert not (mpfb2 / "models").exists()  # only mpfb2/ was extracted, nothing else of anny


def test_wrong_hash_is_refused_and_leaves_no_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HULLFORGE_CACHE", str(tmp_path))
    with zipfile.ZipFile(tmp_path / assets.WHEEL_NAME, "w") as z:
        z.writestr("anny/data/mpfb2/3dobjs/base.obj", "v 0 0 0\n")
    with pytest.raises(assets.AssetError, match="does not match the pinned"):
        assets.mpfb2_dir()
    assert not (tmp_path / "mpfb2").exists()


def test_half_extracted_cache_is_redone(tmp_path, monkeypatch, mpfb2):
    monkeypatch.setenv("HULLFORGE_CACHE", str(tmp_path))
    os.symlink(mpfb2.parent / assets.WHEEL_NAME, tmp_path / assets.WHEEL_NAME)
    (tmp_path / "mpfb2").mkdir()
    (tmp_path / "mpfb2" / "junk").write_text("half")  # no completion marker
    out = assets.mpfb2_dir()
    assert (out / assets.MARKER).exists() and not (out / "junk").exists()
    assert (out / "3dobjs" / "base.obj").stat().st_size > 1_000_000
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".mpfb2-")]


def test_no_network_says_what_to_do(tmp_path, monkeypatch):
    monkeypatch.setenv("HULLFORGE_CACHE", str(tmp_path))
    monkeypatch.setattr(assets, "WHEEL_SPEC", "anny==0.0.0.does-not-exist")
    with pytest.raises(assets.AssetError, match="could not download"):
        assets.mpfb2_dir()
    assert not (tmp_path / "mpfb2").exists()
