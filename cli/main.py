"""Entry point of the ``softarm`` command."""

from __future__ import annotations

import importlib
import sys

import click

from cli.app import STATE, app, err_console
from sysid.errors import SoftarmError

# Each module registers its commands on ``app`` when imported.
COMMAND_MODULES = (
    "cli.simulate_cmd",
)


def _load_commands() -> None:
    for mod in COMMAND_MODULES:
        importlib.import_module(mod)


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit code (0 ok, 1 failure, 2 usage or input error)."""
    _load_commands()
    args = sys.argv[1:] if argv is None else argv
    debug = "--debug" in args
    try:
        app(args=args, prog_name="softarm", standalone_mode=False)
    except SoftarmError as err:
        if debug or STATE.get("debug"):
            raise
        err_console.print(f"error: {err}", markup=False)
        return 2
    except click.exceptions.Exit as ex:
        return int(ex.exit_code or 0)
    except click.exceptions.Abort:
        err_console.print("aborted", markup=False)
        return 1
    except click.ClickException as ex:
        ex.show()
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
