"""Atomic, non-clobbering outputs and checksums."""

from __future__ import annotations

import hashlib

import pytest

from sysid.errors import OutputExistsError
from sysid.fileio import atomic_dir, atomic_write_text, sha256_file


def test_atomic_write_refuses_to_clobber(tmp_path):
    p = atomic_write_text(tmp_path / "a.txt", "one")
    with pytest.raises(OutputExistsError, match="--force"):
        atomic_write_text(p, "two")
    assert p.read_text() == "one"
    atomic_write_text(p, "two", force=True)
    assert p.read_text() == "two"


def test_failed_write_leaves_nothing(tmp_path):
    target = tmp_path / "b.txt"
    from sysid.fileio import atomic_write

    with pytest.raises(RuntimeError):
        with atomic_write(target, "w") as fh:
            fh.write("partial")
            raise RuntimeError("boom")
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []  # no temporary file left behind


def test_atomic_dir_replaces_only_when_complete(tmp_path):
    out = tmp_path / "run"
    with atomic_dir(out) as d:
        (d / "x").write_text("1")
    assert (out / "x").read_text() == "1"
    with pytest.raises(OutputExistsError):
        with atomic_dir(out):
            pass
    with pytest.raises(ValueError):
        with atomic_dir(out, force=True) as d:
            (d / "x").write_text("2")
            raise ValueError("fail midway")
    assert (out / "x").read_text() == "1"  # the old output survives a failed forced run
    with atomic_dir(out, force=True) as d:
        (d / "y").write_text("3")
    assert sorted(p.name for p in out.iterdir()) == ["y"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_sha256_matches_hashlib(tmp_path):
    p = tmp_path / "c.bin"
    data = bytes(range(256)) * 5000
    p.write_bytes(data)
    assert sha256_file(p, chunk=1000) == hashlib.sha256(data).hexdigest()
