"""Entry point of the ``softarm`` command."""

from __future__ import annotations

import importlib
import sys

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
    "cli.validate_cmd",
)


def _load_commands() -> None:
    for mod in COMMAND_MODULES:
        importlib.import_module(mod)


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit code (0 ok, 1 failure, 2 usage or input error).

    Usage errors are reported by the parser (exit 2); a :class:`~sysid.errors.SoftarmError` is
    printed as one line on stderr (exit 2), with the traceback only under ``--debug``.
    """
    _load_commands()
    args = sys.argv[1:] if argv is None else list(argv)
    try:
        app(args=args, prog_name="softarm", standalone_mode=True)
    except SystemExit as ex:
        code = ex.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    except SoftarmError as err:
        if "--debug" in args or STATE.get("debug"):
            raise
        err_console.print(f"error: {err}", markup=False)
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
