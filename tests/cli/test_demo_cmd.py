"""``softarm demo``: the checks that need no pipeline run (argument handling, overwrite refusal)."""

from __future__ import annotations

from pathlib import Path

import pytest

from cli.main import main


def test_refuses_an_existing_output_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    out.mkdir()
    (out / "keep.txt").write_text("mine", encoding="utf-8")
    assert main(["demo", "--out", str(out)]) == 2
    assert "--force" in capsys.readouterr().err
    assert (out / "keep.txt").read_text(encoding="utf-8") == "mine"  # untouched


def test_missing_datasets_fail_cleanly(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--data", str(tmp_path / "empty")]) == 2
    assert "softarm simulate arm001-steps" in capsys.readouterr().err
    # nothing half-written: neither the folder nor its temporary sibling is left
    assert list(tmp_path.iterdir()) == []


def test_help_lists_the_options(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--help"]) == 0
    out = capsys.readouterr().out
    for opt in ("--out", "--force", "--data", "--quick"):
        assert opt in out
