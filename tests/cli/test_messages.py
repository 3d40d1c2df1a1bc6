"""What a command-line user sees: one clean ``warning:`` / ``error:`` line per message.

Python's own warning output (file name, line number, category, the ``warnings.warn(`` source line)
only reaches a real terminal, not pytest's capture, so the warning checks run ``softarm`` in a
subprocess; the error checks run in-process through :func:`cli.main.main`.
"""

from __future__ import annotations

import builtins
import errno
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from cli.main import main

REPO = Path(__file__).resolve().parents[2]
BUNDLED = REPO / "datasets" / "sensorarm" / "test.mcap"

# Runs softarm with the describe step emitting what numpy emits on a division by zero and on the mean
# of an all-NaN column, so the command line's filter is checked independently of any reader's code.
_SCRIPT = """
import sys, numpy as np
import sensing.io
from cli.main import main
real = sensing.io.describe_recording
def noisy(rec):
    np.divide(np.ones(2), np.zeros(2))
    np.nanmean(np.full(3, np.nan))
    return real(rec)
sensing.io.describe_recording = noisy
sys.exit(main(sys.argv[1:]))
"""


def _truncated(tmp_path: Path) -> Path:
    """The bundled MCAP without its last 50 bytes: the data are intact, the summary is damaged."""
    data = BUNDLED.read_bytes()
    p = tmp_path / "cut.mcap"
    p.write_bytes(data[:-50])
    return p


def _softarm(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg", "PYTHONWARNINGS": ""}
    return subprocess.run([sys.executable, "-c", _SCRIPT, *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=120)


def test_a_read_warning_is_one_clean_line_and_numpy_noise_is_hidden(tmp_path):
    log = _truncated(tmp_path)
    run = _softarm("inspect", str(log))
    assert run.returncode == 0, run.stderr
    lines = run.stderr.splitlines()
    damaged = [ln for ln in lines if "summary section is damaged" in ln]
    assert len(damaged) == 1, run.stderr  # once, although the reader and the topic summary both warn
    assert damaged[0].startswith(f"warning: {log}: ")
    for ln in lines:  # nothing of Python's warning machinery, no numpy RuntimeWarning
        assert not re.search(r"\.py:\d+: \w*Warning", ln), ln
        assert "warnings.warn" not in ln and "RuntimeWarning" not in ln and "encountered" not in ln, ln
        assert "Mean of empty slice" not in ln, ln
    warn_lines = [ln for ln in lines if ln.startswith("warning: ")]
    assert len(warn_lines) == len(set(warn_lines))
    assert "/sensors/raw" in run.stdout  # the listing itself is unaffected


def test_debug_shows_every_warning_in_pythons_form(tmp_path):
    run = _softarm("--debug", "inspect", str(_truncated(tmp_path)))
    assert run.returncode == 0, run.stderr
    assert "RuntimeWarning: divide by zero encountered" in run.stderr
    assert "RecordingReadWarning" in run.stderr


def _refuse_open(monkeypatch, target: Path, exc: type[OSError], code: int) -> None:
    """Make ``open`` fail on ``target`` as the operating system would (tests run as root, so chmod
    000 would not stop the read)."""
    real = builtins.open

    def fake(file, *args, **kwargs):
        if isinstance(file, (str, os.PathLike)) and Path(file) == target:
            raise exc(code, os.strerror(code), str(file))
        return real(file, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", fake)


def _err_lines(capsys) -> list[str]:
    return [ln for ln in capsys.readouterr().err.splitlines() if not ln.startswith("reading ")]


@pytest.mark.parametrize(("exc", "code", "fix"), [
    (PermissionError, errno.EACCES, "check the file's permissions"),
    (FileNotFoundError, errno.ENOENT, "check the path"),  # removed between the check and the read
    (IsADirectoryError, errno.EISDIR, "give a file, not a folder"),
])
def test_an_os_read_error_is_one_line_with_exit_code_2(tmp_path, monkeypatch, capsys, exc, code, fix):
    log = tmp_path / "run.mcap"
    log.write_bytes(BUNDLED.read_bytes())
    _refuse_open(monkeypatch, log, exc, code)
    assert main(["inspect", str(log)]) == 2
    assert _err_lines(capsys) == [f"error: {log}: {os.strerror(code)}; {fix}"]
    with pytest.raises(exc):  # the traceback is there for --debug
        main(["--debug", "inspect", str(log)])


def test_a_folder_or_a_missing_recording_is_one_line_with_exit_code_2(tmp_path, capsys):
    folder = tmp_path / "run.mcap"
    folder.mkdir()
    for path in (folder, tmp_path / "missing.mcap"):
        assert main(["inspect", str(path)]) == 2
        err = _err_lines(capsys)
        assert len(err) == 1 and err[0].startswith(f"error: {path}"), err
