"""Atomic, non-clobbering output, file checksums and the time stamp of outputs (used by every writer).

A failed run leaves nothing half-written: data go to a temporary file (or folder) in the target
folder that is renamed over the target only when complete.  Existing outputs are never replaced
unless ``force=True``.  Any operating-system failure while writing (read-only file system,
permission, no space left, file-size limit, a path component that is a file) becomes an
:class:`~sysid.errors.OutputError` whose one-line message names the output path and the cause;
the temporary file or folder, and any parent folder made for it, are removed first.

Files are written with the permissions ``0o666 & ~umask`` and folders with ``0o777 & ~umask``
(what ``open`` and ``mkdir`` give), also the atomically written ones (the temporary files and
folders are made private by :mod:`tempfile` and widened to those modes before the rename).

Time stamps written into outputs come from :func:`output_time`: ``SOURCE_DATE_EPOCH`` (integer
seconds since 1970-01-01 UTC, the reproducible-builds convention) when it is set, else the clock.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import hashlib
import os
import secrets
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from sysid.errors import OutputError, OutputExistsError, ParameterError, SoftarmError

__all__ = [
    "atomic_write",
    "atomic_write_text",
    "atomic_write_bytes",
    "atomic_dir",
    "check_writable",
    "dir_mode",
    "file_mode",
    "output_error",
    "output_time",
    "sha256_file",
    "source_date_epoch",
    "utc_timestamp",
]

_HINTS: dict[int, str] = {
    errno.EROFS: "choose an output on a writable file system",
    errno.EACCES: "choose an output folder you may write to",
    errno.EPERM: "choose an output folder you may write to",
    errno.ENOSPC: "free some space or choose an output on another disk",
    errno.EDQUOT: "free some of your quota or choose an output on another disk",
    errno.EFBIG: "raise the file-size limit (ulimit -f) or choose an output on another file system",
    errno.ENOTDIR: "a part of the path is a file, not a folder; choose another output path",
    errno.EISDIR: "a folder is in the way; choose another output path",
    errno.ENAMETOOLONG: "choose a shorter output path",
}
"""The fix named in an :class:`OutputError`'s message, by errno."""


# ================================================================================ permissions
def _umask() -> int:
    """The process's umask (read without changing it where the system allows)."""
    with contextlib.suppress(OSError, ValueError):
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """Permission bits of a new output file: ``0o666 & ~umask``."""
    return 0o666 & ~_umask()


def dir_mode() -> int:
    """Permission bits of a new output folder: ``0o777 & ~umask``."""
    return 0o777 & ~_umask()


def _widen(target: int | Path, mode: int) -> None:
    """chmod a temporary file (descriptor) or folder to ``mode``; where the file system has no Unix
    permissions (FAT, some network shares: chmod fails with EPERM) the mount decides them anyway."""
    with contextlib.suppress(PermissionError, NotImplementedError):
        if isinstance(target, int):
            os.fchmod(target, mode)
        else:
            os.chmod(target, mode)


# ================================================================================ errors
def output_error(path: str | Path, err: OSError) -> OutputError:
    """The one-line :class:`OutputError` for an OS failure ``err`` while writing ``path``.

    Parameters
    ----------
    path
        The output as the user named it (not a temporary file).
    err
        The operating system's error.

    Returns
    -------
    OutputError
        ``cannot write PATH: <cause> (errno NAME); <fix>``.
    """
    code = err.errno
    if code is None:
        return OutputError(f"cannot write {path}: {err}; choose another output path", path=str(path))
    cause = os.strerror(code)
    cause = cause[:1].lower() + cause[1:]
    hint = _HINTS.get(code, "choose another output path")
    name = errno.errorcode.get(code, str(code))
    return OutputError(f"cannot write {path}: {cause} (errno {name}); {hint}", path=str(path), errno=code)


def _is_within(child: str | os.PathLike[str], parent: Path) -> bool:
    try:
        Path(os.path.abspath(child)).relative_to(os.path.abspath(parent))
    except ValueError:
        return False
    return True


def _convert(err: BaseException, target: Path, tmp: Path | None, *, in_block: bool) -> BaseException:
    """``err`` as an :class:`OutputError` about ``target`` when it is a failure to write there.

    Outside the caller's block every OS error is the writer's own (making folders, the temporary
    file, the rename).  Inside it, an OS error without a file name (a failed ``write``) or naming
    the temporary file/folder (or a file inside it) is about the output; one naming another file
    (an input read inside the block) is passed on unchanged, as are softarm's own errors.
    """
    if not isinstance(err, OSError) or isinstance(err, OutputExistsError):
        return err
    if isinstance(err, OutputError):
        if tmp is not None and err.path is not None and _is_within(err.path, tmp):
            return _rename(err, target, tmp)
        return err
    if isinstance(err, SoftarmError):
        return err
    if not in_block:
        return output_error(target, err)
    names = [n for n in (err.filename, getattr(err, "filename2", None)) if n is not None]
    if not names:
        return output_error(target, err)
    for n in names:
        if tmp is not None and _is_within(n, tmp):
            rel = Path(os.path.abspath(n)).relative_to(os.path.abspath(tmp))
            return output_error(target / rel if rel.parts else target, err)
        if os.path.abspath(n) == os.path.abspath(target):
            return output_error(target, err)
    return err


def _rename(err: OutputError, target: Path, tmp: Path) -> OutputError:
    """The same error for the final location of a file written inside a temporary folder."""
    rel = Path(os.path.abspath(err.path)).relative_to(os.path.abspath(tmp))  # type: ignore[arg-type]
    final = target / rel if rel.parts else target
    if err.errno is None:
        return OutputError(str(err).replace(str(err.path), str(final), 1), path=str(final))
    return output_error(final, OSError(err.errno, os.strerror(err.errno)))


def _make_parents(folder: Path) -> list[Path]:
    """Create ``folder`` and its missing parents (mode ``0o777 & ~umask``); return those made, top first."""
    missing: list[Path] = []
    p = folder
    while not p.exists():
        if p.is_symlink():  # a dangling link: let mkdir report it
            break
        missing.append(p)
        if p.parent == p:
            break
        p = p.parent
    made: list[Path] = []
    try:
        for d in reversed(missing):
            d.mkdir()
            made.append(d)
    except OSError:
        _remove_made(made)
        raise
    return made


def _remove_made(made: list[Path]) -> None:
    """Remove the (empty) parent folders a failed write made, deepest first."""
    for d in reversed(made):
        with contextlib.suppress(OSError):
            d.rmdir()


# ================================================================================ writers
def check_writable(path: str | Path, force: bool) -> Path:
    """Raise :class:`OutputExistsError` if ``path`` exists and ``force`` is false."""
    path = Path(path)
    if path.exists() and not force:
        raise OutputExistsError(f"{path} exists; choose another output or pass --force to overwrite it")
    return path


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "wb", *, force: bool = False) -> Iterator[IO]:
    """Open a temporary file beside ``path``; rename it to ``path`` when the block succeeds.

    The file gets the permissions ``0o666 & ~umask``.  On any failure the temporary file (and any
    parent folder made for it) is removed and an existing ``path`` is left as it was.

    Parameters
    ----------
    path
        Final file name.
    mode
        ``"wb"`` or ``"w"`` (text, UTF-8).
    force
        Replace an existing file.

    Raises
    ------
    OutputExistsError
        ``path`` exists and ``force`` is false.
    OutputError
        The operating system refused the write (read-only, no space, file-size limit, ...).
    """
    path = check_writable(path, force)
    made: list[Path] = []
    tmp: str | None = None
    in_block = False
    try:
        made = _make_parents(path.parent)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            _widen(fd, file_mode())
        except BaseException:
            os.close(fd)
            raise
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8", "newline": ""})) as fh:
            in_block = True
            yield fh
            in_block = False
            fh.flush()
            os.fsync(fh.fileno())
        if path.exists() and not force:  # appeared meanwhile
            raise OutputExistsError(f"{path} appeared while writing; pass --force to overwrite it")
        os.replace(tmp, path)
    except BaseException as err:
        if tmp is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        _remove_made(made)
        new = _convert(err, path, Path(tmp) if tmp is not None else None, in_block=in_block)
        if new is not err:
            raise new from err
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

    With ``force`` an existing folder is replaced only after the new one is complete; if the
    final rename fails, the old folder is put back.  The folder gets the permissions
    ``0o777 & ~umask``.  An OS error while the block writes into the temporary folder is reported
    as an :class:`OutputError` naming the file's final path.

    Raises
    ------
    OutputExistsError
        ``path`` exists and ``force`` is false.
    OutputError
        ``path`` is an existing file (a folder is expected), or the operating system refused a
        write.
    """
    path = check_writable(path, force)
    if (path.exists() or path.is_symlink()) and not path.is_dir():
        raise OutputError(f"cannot write {path}: it is a file, not a folder (even --force replaces only a folder); "
                          "choose another output path", path=str(path), errno=errno.ENOTDIR)
    made: list[Path] = []
    tmp: Path | None = None
    in_block = False
    try:
        made = _make_parents(path.parent)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
        _widen(tmp, dir_mode())
        in_block = True
        yield tmp
        in_block = False
        if path.exists() or path.is_symlink():
            if not force:
                raise OutputExistsError(f"{path} appeared while writing; pass --force to overwrite it")
            old = path.with_name(f".{path.name}.old-{os.getpid()}-{secrets.token_hex(4)}")
            os.replace(path, old)
            try:
                os.replace(tmp, path)
            except BaseException:
                os.replace(old, path)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException as err:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        _remove_made(made)
        new = _convert(err, path, tmp, in_block=in_block)
        if new is not err:
            raise new from err
        raise


# ================================================================================ provenance
def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes (for provenance)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def source_date_epoch() -> int | None:
    """``SOURCE_DATE_EPOCH`` [s since 1970-01-01 UTC], or None when it is unset or empty.

    Raises
    ------
    ParameterError
        It is set to anything but a non-negative integer (the convention asks to fail then).
    """
    raw = os.environ.get("SOURCE_DATE_EPOCH")
    if raw is None or not raw.strip():
        return None
    text = raw.strip()
    if not (text.isascii() and text.isdigit()):
        raise ParameterError(f"SOURCE_DATE_EPOCH={raw!r}: expected integer seconds since 1970-01-01 UTC "
                             "(e.g. from 'git log -1 --format=%ct'); set it to one or unset it")
    return int(text)


def output_time() -> _dt.datetime:
    """The UTC time stamped into outputs: ``SOURCE_DATE_EPOCH`` when set, else now (timezone-aware)."""
    epoch = source_date_epoch()
    if epoch is None:
        return _dt.datetime.now(_dt.UTC)
    return _dt.datetime.fromtimestamp(epoch, _dt.UTC)


def utc_timestamp(fmt: str = "%Y-%m-%dT%H:%M:%SZ") -> str:
    """:func:`output_time` formatted (default ISO 8601 with ``Z``, whole seconds)."""
    return output_time().strftime(fmt)
