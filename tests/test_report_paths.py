"""The default report folder never leaves reports/ (issue 10 item 2: a dataset named '..')."""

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
