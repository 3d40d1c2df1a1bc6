"""The typer application and the pieces every command shares.

Commands live in their own modules (``cli/<name>_cmd.py``) and register on :data:`app`; they parse
arguments, call one library function, show progress on stderr and write files.  Package errors
become one line on stderr and exit code 2 (a traceback only with ``--debug``).
"""

from __future__ import annotations

import typer
from rich.console import Console

import sysid

app = typer.Typer(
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
