"""``softarm simulate``: regenerates a bundled dataset byte for byte through the command line."""

from __future__ import annotations

from pathlib import Path

import pytest

from cli.main import main
from sensing.pipeline.datasets import CARD_NAME, DATASETS, card_checksums
from sysid.fileio import sha256_file

BUNDLED = Path(__file__).resolve().parents[2] / "datasets"


def test_list_names_every_dataset(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "--list"]) == 0
    out = capsys.readouterr().out
    for name in DATASETS:
        assert name in out


def test_regenerates_the_bundled_files_and_never_clobbers(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "load"
    assert main(["simulate", "arm001-known-load", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    listed = card_checksums(BUNDLED / "arm001-known-load" / CARD_NAME)
    for fname, digest in listed.items():
        assert sha256_file(out / fname) == digest
        assert digest in captured.out  # the table printed on stdout
    assert "simulating arm001-known-load" in captured.err
    before = sha256_file(out / "known_load.mcap")
    assert main(["simulate", "arm001-known-load", "--out", str(out)]) == 2
    assert "--force" in capsys.readouterr().err
    assert sha256_file(out / "known_load.mcap") == before
    assert main(["simulate", "arm001-known-load", "--out", str(out), "--force"]) == 0


def test_usage_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "no-such-set", "--out", str(tmp_path / "x")]) == 2
    assert "unknown dataset" in capsys.readouterr().err
    assert main(["simulate", "arm001-steps"]) == 2
    assert "--out" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
