"""Entry point of the ``softarm`` command.

Every message reaches the terminal as one clean line on stderr: ``error: ...`` for a problem
that stops the command (exit 2), ``warning: ...`` for one that does not.  Warnings raised with
:mod:`warnings` anywhere below (a damaged recording, implausible sensor inputs) are printed in
that form once per distinct text, without Python's file, line and category; numpy's
floating-point ``RuntimeWarning`` s (divide by zero, invalid value) are not shown at all.  With
``--debug`` every warning is shown in Python's own form and errors keep their traceback.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import sys
import warnings
from collections.abc import Iterator
from typing import TextIO

from cli.app import STATE, app, err_console
from sysid.errors import SoftarmError

# Each module registers its commands on ``app`` when imported.
COMMAND_MODULES: tuple[str, ...] = (
    "cli.inspect_cmd",
    "cli.demo_cmd",
    "cli.simulate_cmd",
    "cli.train_sensor_cmd",
    "cli.estimate_cmd",
    "cli.observe_cmd",
    "cli.fit_cmd",
    "cli.fit_actuators_cmd",
    "cli.frf_cmd",
    "cli.validate_cmd",
)


# numpy's floating-point warnings and its reductions over empty or all-NaN data: noise for a user
# (the code handles NaN and empty data; --debug shows them)
NUMPY_RUNTIME_WARNINGS = (r"(divide by zero|invalid value|overflow|underflow) encountered"
                          r"|mean of empty slice|all-nan (slice|axis) encountered|degrees of freedom <= 0")


def _load_commands() -> None:
    for mod in COMMAND_MODULES:
        importlib.import_module(mod)


def _debug(args: list[str]) -> bool:
    return "--debug" in args or bool(STATE.get("debug"))


@contextlib.contextmanager
def _clean_warnings(args: list[str]) -> Iterator[None]:
    """Show each distinct warning once as ``warning: <message>`` (Python's own form with ``--debug``)."""
    shown: set[str] = set()
    python_form = warnings.showwarning

    def show(message: Warning | str, category: type[Warning], filename: str, lineno: int,
             file: TextIO | None = None, line: str | None = None) -> None:
        if _debug(args):
            python_form(message, category, filename, lineno, file, line)
            return
        text = " ".join(str(message).split())  # one line, whatever the source wrapped
        if text not in shown:
            shown.add(text)
            err_console.print(f"warning: {text}", markup=False, soft_wrap=True)

    with warnings.catch_warnings():
        if "--debug" in args:  # the root option comes before the command (STATE is set later)
            warnings.simplefilter("default")
        else:
            warnings.filterwarnings("ignore", message=NUMPY_RUNTIME_WARNINGS, category=RuntimeWarning)
        warnings.showwarning = show
        yield


def os_error_line(err: OSError) -> str:
    """One line for an operating-system error: ``<path>: <reason>; <what to do>``."""
    reason = err.strerror or str(err) or type(err).__name__
    if isinstance(err, FileNotFoundError):
        fix = "check the path"
    elif isinstance(err, PermissionError):
        fix = "check the file's permissions"
    elif isinstance(err, IsADirectoryError):
        fix = "give a file, not a folder"
    elif isinstance(err, NotADirectoryError):
        fix = "a part of the path is a file, not a folder; check the path"
    else:
        fix = "check the path and the disk"
    names = [os.fsdecode(f) for f in (err.filename, getattr(err, "filename2", None)) if f is not None]
    where = " -> ".join(names)
    return f"{where}: {reason}; {fix}" if where else f"{reason}; {fix}"


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit code (0 ok, 1 failure, 2 usage or input error).

    Usage errors are reported by the parser (exit 2); a :class:`~sysid.errors.SoftarmError` or
    an :class:`OSError` (a file that cannot be read: missing, a folder, no permission) is printed
    as one line on stderr (exit 2), with the traceback only under ``--debug``.  Warnings are
    printed once each as ``warning: ...`` lines (see the module docstring).
    """
    _load_commands()
    args = sys.argv[1:] if argv is None else list(argv)
    try:
        with _clean_warnings(args):
            app(args=args, prog_name="softarm", standalone_mode=True)
    except SystemExit as ex:
        code = ex.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    except SoftarmError as err:
        if _debug(args):
            raise
        err_console.print(f"error: {err}", markup=False)
        return 2
    except OSError as err:  # after SoftarmError: FileFormatError and OutputError are OSErrors too
        if _debug(args):
            raise
        err_console.print(f"error: {os_error_line(err)}", markup=False)
        return 2
    except KeyboardInterrupt:
        err_console.print("interrupted", markup=False)
        return 130
    return 0


def entry() -> None:
    """Console-script wrapper that exits with :func:`main`'s code."""
    sys.exit(main())


if __name__ == "__main__":  # pragma: no cover
    entry()
