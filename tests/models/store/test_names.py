"""Names that become paths are checked; joined paths never leave their root."""

from __future__ import annotations

import os

import pytest

from models.store.names import MAX_NAME_LEN, PathEscapeError, UnsafeNameError, check_name, path_under


@pytest.mark.parametrize("name", ["default", "tiny_v2", "cmu-13.17", "a", "A1+b", "x" * MAX_NAME_LEN])
def test_good_names_pass(name):
    assert check_name("dataset name", name) == name


@pytest.mark.parametrize(
    "name",
    ["", ".", "..", "../x", "a/b", "/abs", ".hidden", "-rf", "a\x00b", "a b", "a\\b", "a..b", "é", "x" * 129, "a\n"],
)
def test_bad_names_are_refused_naming_the_kind(name):
    with pytest.raises(UnsafeNameError, match="dataset name"):
        check_name("dataset name", name)


def test_non_string_is_refused():
    with pytest.raises(UnsafeNameError, match="shard"):
        check_name("shard", 3)
    assert issubclass(UnsafeNameError, ValueError)


def test_path_under_keeps_inside_and_refuses_escape(tmp_path):
    root = tmp_path / "root"
    (root / "sub").mkdir(parents=True)
    assert path_under(root, "sub", "f.h5") == (root / "sub" / "f.h5").resolve()
    assert path_under(root) == root.resolve()
    for parts in (("..",), ("..", "README.md"), ("sub", "..", "..", "x"), ("/etc/passwd",)):
        with pytest.raises(PathEscapeError):
            path_under(root, *parts)


def test_path_under_refuses_symlink_out_of_root(tmp_path):
    root = tmp_path / "root"
    root.mkdir()
    outside = tmp_path / "outside"
    outside.mkdir()
    os.symlink(outside, root / "link")
    with pytest.raises(PathEscapeError, match="outside"):
        path_under(root, "link", "file")
    os.symlink(root / "inner_target", root / "inner")  # a link that stays inside is fine
    assert path_under(root, "inner") == (root / "inner_target").resolve()
