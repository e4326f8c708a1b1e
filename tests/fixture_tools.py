"""Shared helpers for bad-input tests on copied fixture directories."""

import shutil

import pytest

from benchmark.errors import BadInput


def copy_fixture(source, target):
    for p in source.iterdir():
        shutil.copy(p, target / p.name)
    return target


def rewrite(path, line, edit):
    """Replace 1-based `line` of `path` by edit(old line)."""
    lines = path.read_text().splitlines()
    lines[line - 1] = edit(lines[line - 1])
    path.write_text("\n".join(lines) + "\n")


def load_error(adapter, directory):
    """The BadInput that loading `directory` raises (its exit code is 2)."""
    with pytest.raises(BadInput) as info:
        adapter.load(directory, {}, progress=False)
    assert info.value.exit_code == 2
    return info.value
