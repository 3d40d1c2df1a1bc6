"""The typer application and the pieces every command shares.

Commands live in their own modules (``cli/<name>_cmd.py``) and register on :data:`app`; they parse
arguments, call one library function, show progress on stderr and write files.  Package errors
become one line on stderr and exit code 2 (a traceback only with ``--debug``).  Every command that
writes checks its output path first (:func:`check_output_path`), before it reads any input.
"""

from __future__ import annotations

import errno
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Literal

import typer
import typer.core
from rich.console import Console

import sysid


def plain_brackets(text: str) -> str:
    """``text`` with every ``[...]`` escaped for rich markup, so that units such as ``[m]`` are shown.

    Help strings are plain text: ``[m]``, ``[s]`` or ``[arm] lengths_m`` would otherwise be read
    as rich markup tags and vanish from ``--help``.  Brackets already escaped (``\\[s]``) are
    escaped once, not twice.
    """
    from rich.markup import escape

    return escape(text.replace("\\[", "["))


class PlainHelpCommand(typer.core.TyperCommand):
    """A command whose help texts (its own and its parameters') are shown as written (:func:`plain_brackets`)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if self.help:
            self.help = plain_brackets(self.help)
        for p in self.params:
            if getattr(p, "help", None):
                p.help = plain_brackets(p.help)


class _Typer(typer.Typer):
    """``typer.Typer`` whose commands are :class:`PlainHelpCommand` unless told otherwise."""

    def command(self, *args: Any, **kwargs: Any) -> Any:
        kwargs.setdefault("cls", PlainHelpCommand)
        return super().command(*args, **kwargs)


app = _Typer(
    name="softarm",
    help="Turn soft-arm lab recordings into model parameters, sensor models and contact estimates.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

err_console = Console(stderr=True, highlight=False, soft_wrap=True)
"""Progress and messages (stderr); machine-readable output goes to stdout."""

STATE: dict[str, bool] = {"debug": False}


def _version(value: bool) -> None:
    if value:
        typer.echo(f"softarm {sysid.__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version and exit."),
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks on errors."),
) -> None:
    """softarm: identification, sensing and contact estimation for PCC soft arms."""
    STATE["debug"] = debug


def _resolved(p: str | Path) -> Path:
    """Absolute path with symbolic links followed as far as the path exists."""
    return Path(os.path.realpath(os.path.abspath(os.fspath(p))))


def input_files(inputs: Iterable[str | Path | None]) -> list[Path]:
    """The files the inputs name: each part of a session ``a.mcap+b.c3d`` (:mod:`sensing.io.sessions`),
    every other path as it is; ``None`` entries are skipped."""
    from sensing.io.sessions import session_files

    return [f for p in inputs if p is not None for f in session_files(p)]


def beside_manifests(recordings: Iterable[str | Path | None], name: str = "manifest.toml") -> list[Path]:
    """The manifests found beside the recordings, or beside each file of a session (read when no
    ``--manifest`` is given)."""
    out = []
    for r in input_files(recordings):
        if (r.parent / name).is_file():
            out.append(r.parent / name)
    return out


def check_output_path(
    out: str | Path,
    inputs: Iterable[str | Path | None] = (),
    *,
    force: bool = False,
    kind: Literal["folder", "file"] = "folder",
    option: str = "--out",
) -> Path:
    """Refuse an output path that cannot be written safely; call it before reading any input.

    Refused, with one line naming the paths (even with ``force``): an output that is an input,
    holds an input (``--force`` would delete it) or lies inside an input folder, paths compared
    after resolving symbolic links; an existing file where a folder is expected and an existing
    folder where a file is expected; a path with a file among its parent folders.  Then, without
    ``force``, an existing output.

    Parameters
    ----------
    out
        The output folder or file.
    inputs
        Every file or folder the command reads (recordings, manifests, params, models, settings);
        None entries are skipped, and each file of a session ``a.mcap+b.c3d`` counts.
    force
        Whether an existing output of the right kind may be replaced.
    kind
        ``"folder"`` or ``"file"``: what the command writes at ``out``.
    option
        The option's name, for the message.

    Returns
    -------
    Path
        ``out``.

    Raises
    ------
    OutputError
        The output clashes with an input or is of the wrong kind.
    OutputExistsError
        It exists and ``force`` is false.
    ParameterError
        ``SOURCE_DATE_EPOCH`` is set but not an integer.
    FileFormatError
        A file of a session is not found.
    """
    from sysid.errors import OutputError
    from sysid.fileio import check_writable, output_error, source_date_epoch

    source_date_epoch()  # a malformed SOURCE_DATE_EPOCH fails now, not when the outputs are stamped
    out = Path(out)
    target = _resolved(out)
    for p in input_files(inputs):  # each file of a session a.mcap+b.c3d
        src = _resolved(p)
        if src == target:
            raise OutputError(f"{option} {out} is the input {p}; choose another output path, outside the inputs",
                              path=str(out))
        if src.is_relative_to(target):
            raise OutputError(f"{option} {out} holds the input {p} (replacing it would delete the input); "
                              "choose an output outside the inputs", path=str(out))
        if target.is_relative_to(src):
            raise OutputError(f"{option} {out} lies inside the input {p}; choose an output outside the inputs",
                              path=str(out))
    if out.exists() or out.is_symlink():
        if kind == "folder" and not out.is_dir():
            raise OutputError(f"{option} {out} is a file, but a folder is expected (--force replaces only a "
                              "folder); choose a new folder name", path=str(out), errno=errno.ENOTDIR)
        if kind == "file" and out.is_dir():
            raise OutputError(f"{option} {out} is a folder, but a file is expected (--force replaces only a "
                              "file); choose a file name", path=str(out), errno=errno.EISDIR)
    else:
        parent = target.parent
        while not parent.exists() and parent != parent.parent:
            parent = parent.parent
        if parent.exists() and not parent.is_dir():
            raise output_error(out, OSError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), str(parent)))
    return check_writable(out, force)
