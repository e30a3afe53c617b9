"""Names that become paths stay under their root (issue 10 item 2: a dataset named "..")."""

from __future__ import annotations

import os

import pytest

from training.report import report_dir


def test_report_dir_stays_under_reports(tmp_path):
    base = tmp_path / "reports"
    base.mkdir()
    assert report_dir("tiny", base) == (base / "tiny").resolve()
    for bad in ("..", "../README.md", "a/b", ".git", ""):
        with pytest.raises(ValueError, match="report folder"):
            report_dir(bad, base)
    os.symlink(tmp_path, base / "escape")
    with pytest.raises(ValueError, match="outside"):
        report_dir("escape", base)


@pytest.mark.parametrize("name", ["..", "../x", "a/b", ".x"])
def test_build_refuses_an_unsafe_dataset_name_before_writing(tmp_path, monkeypatch, name):
    import dataclasses

    from datagen.dataset.build import build
    from datagen.dataset.config import load_config

    monkeypatch.chdir(tmp_path)
    config = dataclasses.replace(load_config("tiny"), name=name)
    for out in (None, tmp_path / "out"):
        with pytest.raises(ValueError, match="field 'name'"):
            build(config, out=out, progress=False)
    assert list(tmp_path.iterdir()) == []
