"""Atomic, non-clobbering outputs and checksums."""

from __future__ import annotations

import contextlib
import datetime as dt
import errno
import hashlib
import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from sysid.errors import OutputError, OutputExistsError, ParameterError
from sysid.fileio import (
    atomic_dir,
    atomic_write,
    atomic_write_text,
    output_time,
    sha256_file,
    source_date_epoch,
    utc_timestamp,
)

REPO = Path(__file__).resolve().parents[2]


def test_atomic_write_refuses_to_clobber(tmp_path):
    p = atomic_write_text(tmp_path / "a.txt", "one")
    with pytest.raises(OutputExistsError, match="--force"):
        atomic_write_text(p, "two")
    assert p.read_text() == "one"
    atomic_write_text(p, "two", force=True)
    assert p.read_text() == "two"


def test_failed_write_leaves_nothing(tmp_path):
    target = tmp_path / "b.txt"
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


# ------------------------------------------------------------------ OS errors, permissions, time stamps


@contextlib.contextmanager
def _umask(mask: int):
    old = os.umask(mask)
    try:
        yield
    finally:
        os.umask(old)


def _modes(root: Path) -> dict[str, int]:
    """Permission bits of ``root`` and everything below it, by relative path."""
    out = {".": stat.S_IMODE(root.stat().st_mode)}
    for p in root.rglob("*"):
        out[str(p.relative_to(root))] = stat.S_IMODE(p.stat().st_mode)
    return out


@pytest.mark.parametrize("mask", [0o022, 0o002, 0o077])
def test_atomic_outputs_get_the_modes_of_open_and_mkdir(tmp_path, mask):
    """The modes the umask gives a plain ``open``/``mkdir``, not mkstemp's 0600 or mkdtemp's 0700."""
    with _umask(mask):
        f = atomic_write_text(tmp_path / "a" / "b.txt", "x")
        with atomic_dir(tmp_path / "run") as d:
            atomic_write_text(d / "params.toml", "k = 1\n")
            (d / "report").mkdir()
            (d / "report" / "summary.md").write_text("# s\n", encoding="utf-8")
        plain_file, plain_dir = tmp_path / "plain.txt", tmp_path / "plain"
        plain_file.write_text("p", encoding="utf-8")  # what the system gives without softarm in between
        plain_dir.mkdir()
    want_file, want_dir = stat.S_IMODE(plain_file.stat().st_mode), stat.S_IMODE(plain_dir.stat().st_mode)
    assert want_file == 0o666 & ~mask and want_dir == 0o777 & ~mask
    assert stat.S_IMODE(f.stat().st_mode) == want_file
    assert stat.S_IMODE(f.parent.stat().st_mode) == want_dir
    for rel, mode in _modes(tmp_path / "run").items():
        is_dir = (tmp_path / "run" / rel).is_dir()
        assert mode == (want_dir if is_dir else want_file), rel


def test_a_file_among_the_parents_is_one_output_error(tmp_path):
    (tmp_path / "runs").write_text("a file where a folder should be", encoding="utf-8")
    with pytest.raises(OutputError) as info:
        atomic_write_text(tmp_path / "runs" / "fit" / "params.toml", "x")
    msg = str(info.value)
    assert msg == (f"cannot write {tmp_path / 'runs' / 'fit' / 'params.toml'}: not a directory (errno ENOTDIR); "
                   "a part of the path is a file, not a folder; choose another output path")
    assert info.value.errno == errno.ENOTDIR and isinstance(info.value, OSError)
    with pytest.raises(OutputError, match=r"cannot write .*runs/fit: not a directory \(errno ENOTDIR\)"):
        with atomic_dir(tmp_path / "runs" / "fit"):
            pass
    assert sorted(p.name for p in tmp_path.iterdir()) == ["runs"]
    assert (tmp_path / "runs").read_text(encoding="utf-8") == "a file where a folder should be"


def test_an_existing_file_is_never_replaced_by_a_folder(tmp_path):
    f = tmp_path / "out"
    f.write_bytes(b"keep")
    with pytest.raises(OutputError, match="is a file, not a folder"):
        with atomic_dir(f, force=True) as d:
            (d / "x").write_text("1", encoding="utf-8")
    assert f.read_bytes() == b"keep" and sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_failed_write_removes_the_parent_folders_it_made(tmp_path):
    with pytest.raises(RuntimeError):
        with atomic_write(tmp_path / "new" / "deeper" / "x.txt", "w") as fh:
            fh.write("partial")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "kept").mkdir()  # a folder that was there before stays
    with pytest.raises(RuntimeError):
        with atomic_dir(tmp_path / "kept" / "a" / "run"):
            raise RuntimeError("boom")
    assert [p.name for p in tmp_path.rglob("*")] == ["kept"]


def test_no_space_at_the_final_rename_puts_the_old_folder_back(tmp_path, monkeypatch):
    out = tmp_path / "run"
    with atomic_dir(out) as d:
        (d / "x").write_text("old", encoding="utf-8")
    real_replace = os.replace

    def replace(src, dst):
        if Path(src).name.endswith(".tmp"):  # the new folder moving into place
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(src))
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OutputError) as info:
        with atomic_dir(out, force=True) as d:
            (d / "x").write_text("new", encoding="utf-8")
    assert str(info.value) == (f"cannot write {out}: no space left on device (errno ENOSPC); "
                               "free some space or choose an output on another disk")
    assert (out / "x").read_text(encoding="utf-8") == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # no temporary or moved-away folder


def test_a_failed_write_inside_a_folder_names_its_final_path(tmp_path, monkeypatch):
    real_replace = os.replace

    def replace(src, dst):
        if Path(dst).name == "params.toml":
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(src), str(dst))
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OutputError) as info:
        with atomic_dir(tmp_path / "fit") as d:
            atomic_write_text(d / "params.toml", "k = 1\n")
    assert str(info.value).startswith(f"cannot write {tmp_path / 'fit' / 'params.toml'}: read-only file system "
                                      "(errno EROFS); ")
    assert list(tmp_path.iterdir()) == []


def test_an_input_error_inside_the_block_is_not_relabelled(tmp_path):
    missing = tmp_path / "input.mcap"
    with pytest.raises(FileNotFoundError) as info:
        with atomic_dir(tmp_path / "run"):
            sha256_file(missing)
    assert not isinstance(info.value, OutputError) and info.value.filename == str(missing)
    assert list(tmp_path.iterdir()) == []


_EFBIG_CHILD = """
import json, resource, signal, sys
from pathlib import Path
from sysid.fileio import atomic_write_bytes
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write then fails with EFBIG instead of killing us
resource.setrlimit(resource.RLIMIT_FSIZE, (4096, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
try:
    atomic_write_bytes(Path(sys.argv[1]), b"x" * 10000, force=True)
except Exception as err:
    print(json.dumps({"type": type(err).__name__, "message": str(err), "errno": getattr(err, "errno", None)}))
"""


def test_file_size_limit_is_one_output_error_and_keeps_the_old_file(tmp_path):
    target = tmp_path / "big.bin"
    target.write_bytes(b"old bytes")
    res = subprocess.run([sys.executable, "-c", _EFBIG_CHILD, str(target)], capture_output=True, text=True,
                         cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=120)
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout)
    assert got == {"type": "OutputError", "errno": errno.EFBIG,
                   "message": f"cannot write {target}: file too large (errno EFBIG); raise the file-size limit "
                              "(ulimit -f) or choose an output on another file system"}
    assert target.read_bytes() == b"old bytes"
    assert [p.name for p in tmp_path.iterdir()] == ["big.bin"]


def test_source_date_epoch(monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    assert source_date_epoch() == 1700000000
    # 1700000000 s = 19675 days (2023-11-14) + 80000 s (22:13:20) after 1970-01-01
    assert output_time() == dt.datetime(2023, 11, 14, 22, 13, 20, tzinfo=dt.UTC)
    assert utc_timestamp() == "2023-11-14T22:13:20Z"
    for bad in ("yesterday", "1.5", "-3", "0x10"):
        monkeypatch.setenv("SOURCE_DATE_EPOCH", bad)
        with pytest.raises(ParameterError, match="SOURCE_DATE_EPOCH"):
            output_time()
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "")
    before = dt.datetime.now(dt.UTC)
    assert before - dt.timedelta(seconds=1) <= output_time() <= dt.datetime.now(dt.UTC) + dt.timedelta(seconds=1)


@pytest.mark.parametrize("suffix", [".svg", ".pdf", ".png"])
def test_saved_figures_depend_only_on_the_figure(tmp_path, monkeypatch, suffix):
    """Same figure, same bytes (SVG ids are salted at random unless the salt is fixed)."""
    from sysid.identify.plots import _figure, save_figure

    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    blobs = []
    for k in range(2):
        fig = _figure(3, 2)
        fig.add_subplot().plot([0, 1, 2], [0, 1, 4])
        blobs.append(save_figure(fig, tmp_path / f"f{k}{suffix}").read_bytes())
    assert blobs[0] == blobs[1]
    if suffix == ".svg":
        assert b"<dc:date>2023-11-14T22:13:20</dc:date>" in blobs[0]
    if suffix == ".pdf":
        assert b"D:20231114221320" in blobs[0]
