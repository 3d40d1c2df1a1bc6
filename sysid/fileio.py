"""Atomic, non-clobbering output and file checksums (used by every writer in softarm).

A failed run leaves nothing half-written: data go to a temporary file in the target folder that is
renamed over the target only when complete.  Existing outputs are never replaced unless
``force=True``.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from sysid.errors import OutputExistsError

__all__ = ["atomic_write", "atomic_write_text", "atomic_write_bytes", "atomic_dir", "check_writable", "sha256_file"]


def check_writable(path: str | Path, force: bool) -> Path:
    """Raise :class:`OutputExistsError` if ``path`` exists and ``force`` is false."""
    path = Path(path)
    if path.exists() and not force:
        raise OutputExistsError(f"{path} exists; choose another output or pass --force to overwrite it")
    return path


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "wb", *, force: bool = False) -> Iterator[IO]:
    """Open a temporary file beside ``path``; rename it to ``path`` when the block succeeds.

    Parameters
    ----------
    path
        Final file name.
    mode
        ``"wb"`` or ``"w"`` (text, UTF-8).
    force
        Replace an existing file.
    """
    path = check_writable(path, force)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8", "newline": ""})) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        if path.exists() and not force:  # appeared meanwhile
            raise OutputExistsError(f"{path} appeared while writing; pass --force to overwrite it")
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | Path, text: str, *, force: bool = False) -> Path:
    """Write text atomically; returns the path."""
    with atomic_write(path, "w", force=force) as fh:
        fh.write(text)
    return Path(path)


def atomic_write_bytes(path: str | Path, data: bytes, *, force: bool = False) -> Path:
    """Write bytes atomically; returns the path."""
    with atomic_write(path, "wb", force=force) as fh:
        fh.write(data)
    return Path(path)


@contextlib.contextmanager
def atomic_dir(path: str | Path, *, force: bool = False) -> Iterator[Path]:
    """Build an output folder in a temporary sibling; move it into place when the block succeeds.

    With ``force`` an existing folder is replaced only after the new one is complete.
    """
    path = check_writable(path, force)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        if path.exists():
            if not force:
                raise OutputExistsError(f"{path} appeared while writing; pass --force to overwrite it")
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes (for provenance)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()
