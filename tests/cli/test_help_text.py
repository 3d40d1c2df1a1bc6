"""``--help`` of every command shows its help texts as written: bracketed units ([m], [s], [arm] ...) survive."""

from __future__ import annotations

import importlib
import inspect
import re
import typing

import pytest
import typer.models

from cli.app import app
from cli.main import COMMAND_MODULES, main

BRACKETED = re.compile(r"\\?\[[^\[\]]*\]")
"""A bracketed token in a help string, escaped for rich (``\\[s]``) or not (``[m]``)."""

BOX = str.maketrans({c: " " for c in "│╭╮╰╯─┃━┏┓┗┛"})


def _flat(text: str) -> str:
    """Rendered help without the panels' box drawing, whitespace collapsed (wrapped lines joined)."""
    return " ".join(text.translate(BOX).split())


def _source_helps(callback: typing.Callable[..., object]) -> list[tuple[str, str]]:
    """``(parameter, help)`` of every argument and option as written in the command's source."""
    hints = typing.get_type_hints(callback, include_extras=True)
    out = []
    for name, par in inspect.signature(callback).parameters.items():
        infos = [m for m in getattr(hints.get(name), "__metadata__", ()) if isinstance(m, typer.models.ParameterInfo)]
        if isinstance(par.default, typer.models.ParameterInfo):
            infos.append(par.default)
        out += [(name, i.help) for i in infos if i.help]
    doc = inspect.getdoc(callback)
    return out + ([("(command help)", doc)] if doc else [])


def _commands() -> list[typer.models.CommandInfo]:
    for mod in COMMAND_MODULES:
        importlib.import_module(mod)
    return list(app.registered_commands)


def test_every_command_is_checked():
    names = {c.name or c.callback.__name__ for c in _commands()}
    assert {"train-sensor", "estimate", "fit", "validate", "observe"} <= names


@pytest.mark.parametrize("command", [c.name or c.callback.__name__ for c in _commands()])
def test_help_keeps_every_bracketed_token(command, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "400")  # long lines: fewer wraps (wrapped ones are joined back anyway)
    info = next(c for c in _commands() if (c.name or c.callback.__name__) == command)
    assert main([command, "--help"]) == 0
    shown = _flat(capsys.readouterr().out)
    tokens = [(p, " ".join(t.lstrip("\\").split())) for p, h in _source_helps(info.callback)
              for t in BRACKETED.findall(h)]
    missing = [(p, t) for p, t in tokens if t not in shown]
    assert not missing, f"{command} --help lost {missing}"
    assert "\\[" not in shown  # an escape written in the source is not shown either


def test_train_sensor_and_estimate_show_their_units(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "400")
    assert main(["train-sensor", "--help"]) == 0
    shown = _flat(capsys.readouterr().out)
    for token in ("each segment [m]", "backbone [m]", "[arm] sensor_radius_m", "the splits [s]",
                  "[s from the start of each recording]", "mocap stamp [s]"):
        assert token in shown, token
    assert main(["estimate", "--help"]) == 0
    assert "mocap stamp [s] of RECORDING" in _flat(capsys.readouterr().out)
