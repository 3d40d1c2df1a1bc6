"""What every softarm command does with its outputs: OS errors, inputs, permissions, reproducible bytes.

The recordings are copies of the bundled datasets in tmp_path.  Commands run in-process through
``cli.main.main`` (stderr captured), or in a subprocess where a resource limit must not touch pytest.
"""

from __future__ import annotations

import errno
import hashlib
import os
import re
import shutil
import stat
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from cli.main import main

REPO = Path(__file__).resolve().parents[2]
DATASETS = REPO / "datasets"
EPOCH = 1700000000
EPOCH_ISO = "2023-11-14T22:13:20Z"  # 1700000000 s = 19675 days (to 2023-11-14) + 80000 s (22:13:20)


def _digests(root: Path) -> dict[str, str]:
    """SHA-256 of every file under ``root`` (or of ``root`` itself), by relative path."""
    if root.is_file():
        return {".": hashlib.sha256(root.read_bytes()).hexdigest()}
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _one_error(err: str) -> str:
    """The single ``error:`` line of a failed command's stderr (progress lines may come before it)."""
    assert "Traceback" not in err, err
    errors = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, err
    assert err.strip().splitlines()[-1] == errors[0], err  # nothing after it
    return errors[0]


def _no_temporaries(folder: Path) -> None:
    """No temporary file or folder (``.<name>.*.tmp``, ``.<name>.old-*``) is left in ``folder``."""
    left = [p.name for p in folder.iterdir() if p.name.startswith(".")]
    assert left == [], left


@pytest.fixture
def rec(tmp_path: Path) -> Path:
    """A copy of the bundled step records (three MCAP files and their manifest.toml)."""
    dst = tmp_path / "rec"
    shutil.copytree(DATASETS / "arm001-steps", dst)
    return dst


@pytest.fixture
def params(tmp_path: Path) -> Path:
    """The simulator's truth arm as a params file (what softarm validate and observe read)."""
    dst = tmp_path / "params.toml"
    shutil.copyfile(DATASETS / "arm001-steps" / "truth.toml", dst)
    return dst


@pytest.fixture
def no_reading(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every input reader raises: a command that reads before checking its output fails the test."""
    import sensing.contact.observer
    import sensing.io
    import sensing.pipeline.load
    import sensing.sensors.export
    import sysid.identify.results

    def boom(*args: object, **kwargs: object) -> None:
        raise AssertionError(f"an input was read before the output was checked: {args}")

    for mod, name in ((sensing.io, "read_recording"), (sensing.io, "detect_format"),
                      (sensing.pipeline.load, "load_experiments"), (sysid.identify.results, "read_params_toml"),
                      (sensing.contact.observer, "load_params"), (sensing.sensors.export, "load_model")):
        monkeypatch.setattr(mod, name, boom)


# ============================================================================ --force never touches an input
def test_force_never_replaces_the_folder_of_the_recording(rec, params, no_reading, capsys):
    before = _digests(rec)
    assert main(["validate", str(params), str(rec / "step_300.mcap"), "--out", str(rec), "--force"]) == 2
    line = _one_error(capsys.readouterr().err)
    assert line == (f"error: --out {rec} holds the input {rec / 'step_300.mcap'} (replacing it would delete the "
                    "input); choose an output outside the inputs")
    assert _digests(rec) == before  # the recordings and their manifest.toml
    _no_temporaries(rec.parent)


@pytest.mark.parametrize("case", [
    "fit-holds", "validate-is", "validate-inside-bag", "observe-holds", "train-holdout", "estimate-inside-model",
    "estimate-is", "inspect-is", "demo-data", "fit-settings",
])
def test_every_command_refuses_an_output_over_or_inside_an_input(case, tmp_path, rec, params, no_reading, capsys):
    step = rec / "step_300.mcap"
    bag, model, data = tmp_path / "bag", tmp_path / "model", tmp_path / "data"
    for d in (bag, model, data):
        d.mkdir()
        (d / "content.bin").write_bytes(os.urandom(64))
    settings = tmp_path / "fit.toml"
    settings.write_text("[fit]\nn_refine = 1\n", encoding="utf-8")
    argv, want = {
        "fit-holds": (["fit", str(step), "--out", str(rec), "--force"], "holds the input"),
        "validate-is": (["validate", str(params), str(step), "--out", str(step), "--force"], "is the input"),
        "validate-inside-bag": (["validate", str(params), str(bag), "--out", str(bag / "val")], "lies inside the input"),
        "observe-holds": (["observe", str(params), str(step), "--out", str(tmp_path), "--force"], "holds the input"),
        "train-holdout": (["train-sensor", str(step), "--holdout", str(bag), "--out", str(bag), "--force"],
                          "is the input"),
        "estimate-inside-model": (["estimate", str(model), str(step), "--out", str(model / "q.mcap")],
                                  "lies inside the input"),
        "estimate-is": (["estimate", str(model), str(step), "--out", str(step), "--force"], "is the input"),
        "inspect-is": (["inspect", str(step), "--manifest-out", str(step), "--force"], "is the input"),
        "demo-data": (["demo", "--data", str(data), "--out", str(data), "--force"], "is the input"),
        "fit-settings": (["fit", str(step), "--settings", str(settings), "--out", str(settings), "--force"],
                         "is the input"),
    }[case]
    before = {p: _digests(p) for p in (rec, params, bag, model, data, settings)}
    assert main(argv) == 2
    line = _one_error(capsys.readouterr().err)
    assert want in line and ("--out" in line or "--manifest-out" in line), line
    assert {p: _digests(p) for p in before} == before


def test_an_output_of_the_wrong_kind_is_refused_even_with_force(tmp_path, rec, params, no_reading, capsys):
    step = rec / "step_300.mcap"
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes", encoding="utf-8")
    folder = tmp_path / "drafts.mcap"
    folder.mkdir()
    (folder / "keep").write_text("keep", encoding="utf-8")
    # a folder is expected, the path is a file
    assert main(["validate", str(params), str(step), "--out", str(notes), "--force"]) == 2
    assert "is a file, but a folder is expected" in _one_error(capsys.readouterr().err)
    # a file is expected, the path is a folder
    assert main(["inspect", str(step), "--manifest-out", str(folder), "--force"]) == 2
    assert "is a folder, but a file is expected" in _one_error(capsys.readouterr().err)
    model = tmp_path / "model"
    model.mkdir()
    assert main(["estimate", str(model), str(step), "--out", str(folder), "--force"]) == 2
    assert "is a folder, but a file is expected" in _one_error(capsys.readouterr().err)
    # a file among the parent folders: refused before anything is read
    assert main(["validate", str(params), str(step), "--out", str(notes / "val")]) == 2
    line = _one_error(capsys.readouterr().err)
    assert line.startswith(f"error: cannot write {notes / 'val'}: not a directory (errno ENOTDIR)"), line
    assert notes.read_text(encoding="utf-8") == "my notes" and (folder / "keep").read_text(encoding="utf-8") == "keep"


def test_a_malformed_source_date_epoch_fails_before_any_reading(rec, params, no_reading, capsys, monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "yesterday")
    assert main(["validate", str(params), str(rec / "step_300.mcap"), "--out", str(rec.parent / "val")]) == 2
    assert "SOURCE_DATE_EPOCH='yesterday'" in _one_error(capsys.readouterr().err)


# ============================================================================ OS errors while writing
def test_no_space_at_the_final_rename_keeps_the_old_output(tmp_path, rec, params, capsys, monkeypatch):
    val = tmp_path / "val"
    argv = ["validate", str(params), str(rec / "step_300.mcap"), "--out", str(val), "--no-figures"]
    assert main(argv) == 0
    capsys.readouterr()
    before = _digests(val)
    real_replace = os.replace

    def replace(src: str, dst: str) -> None:
        if Path(dst) == val and Path(src).name.endswith(".tmp"):  # the new folder moving into place
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(src))
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    assert main([*argv, "--force"]) == 2
    line = _one_error(capsys.readouterr().err)
    assert line == (f"error: cannot write {val}: no space left on device (errno ENOSPC); free some space or choose "
                    "an output on another disk")
    assert _digests(val) == before
    _no_temporaries(tmp_path)


def test_a_read_only_folder_is_one_line(tmp_path, rec, params, capsys, monkeypatch):
    ro = tmp_path / "ro"
    ro.mkdir()
    real_mkdir = os.mkdir

    def mkdir(path: str, *args: object, **kwargs: object) -> None:
        if Path(path).parent == ro:  # tests run as root: a read-only file system is simulated here
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))
        real_mkdir(path, *args, **kwargs)

    monkeypatch.setattr(os, "mkdir", mkdir)
    assert main(["validate", str(params), str(rec / "step_300.mcap"), "--out", str(ro / "val"), "--no-figures"]) == 2
    line = _one_error(capsys.readouterr().err)
    assert line == (f"error: cannot write {ro / 'val'}: read-only file system (errno EROFS); choose an output on a "
                    "writable file system")
    assert list(ro.iterdir()) == []


_LIMITED = """
import resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit then fails with EFBIG
from cli.main import main
import sensing.pipeline.outputs, sensing.pipeline.report, sysid.identify.plots, sysid.identify.validation  # imported before the limit
limit = int(sys.argv[1])
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
sys.exit(main(sys.argv[2:]))
"""


def test_the_file_size_limit_is_one_line_and_keeps_the_old_output(tmp_path, rec, params, capsys):
    val = tmp_path / "val"
    argv = ["validate", str(params), str(rec / "step_300.mcap"), "--out", str(val)]
    assert main([*argv, "--no-figures"]) == 0  # the old output (small files only)
    capsys.readouterr()
    before = _digests(val)
    # validation.json and summary.md (a few kB) fit; the first figure (about 70 kB) and the predicted-q
    # overlay (about 120 kB) do not
    limit = 32 * 1024
    assert max((val / f).stat().st_size for f in before if not str(f).startswith("predicted")) < limit
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    res = subprocess.run([sys.executable, "-c", _LIMITED, str(limit), *argv, "--force"], capture_output=True,
                         text=True, env=env, cwd=tmp_path, timeout=300)
    assert res.returncode == 2, res.stderr
    line = _one_error(res.stderr)
    written = re.fullmatch(rf"error: cannot write {re.escape(str(val))}/(\S+): file too large \(errno EFBIG\); .+", line)
    assert written and written.group(1) in ("measured_vs_predicted.png", "predicted/step_300.mcap"), line
    assert _digests(val) == before
    _no_temporaries(tmp_path)


# ============================================================================ permissions and reproducible bytes
@pytest.fixture(scope="module")
def two_fits(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict[Path, int]]:
    """``softarm fit`` twice on the same record with the same settings and SOURCE_DATE_EPOCH, under umask
    0o022 and then 0o002."""
    root = tmp_path_factory.mktemp("fits")
    rec = root / "rec"
    shutil.copytree(DATASETS / "arm001-steps", rec)
    # one record, a 3-value grid (3^5 points), one short refinement: seconds, yet every output is written
    argv = ["fit", str(rec / "step_300.mcap"), "--mass-kg", "0.034", "--gamma-grid", "0.04:0.4:3",
            "--n-refine", "1", "--max-nfev", "5", "--no-swap-check"]
    old_env = os.environ.get("SOURCE_DATE_EPOCH")
    os.environ["SOURCE_DATE_EPOCH"] = str(EPOCH)
    outs, masks = [], {}
    try:
        for k, mask in enumerate((0o022, 0o002)):
            out = root / f"fit{k}"
            old_mask = os.umask(mask)
            try:
                assert main([*argv, "--out", str(out)]) == 0
            finally:
                os.umask(old_mask)
            outs.append(out)
            masks[out] = mask
    finally:
        if old_env is None:
            os.environ.pop("SOURCE_DATE_EPOCH", None)
        else:
            os.environ["SOURCE_DATE_EPOCH"] = old_env
    return outs[0], outs[1], masks


@pytest.mark.slow
def test_every_output_follows_the_umask(two_fits):
    first, second, masks = two_fits
    for out in (first, second):
        mask = masks[out]
        paths = [out, *out.rglob("*")]
        assert any(p.is_dir() for p in paths[1:]) and sum(p.is_file() for p in paths) >= 5  # a real tree
        for p in paths:
            want = (0o777 if p.is_dir() else 0o666) & ~mask
            assert stat.S_IMODE(p.stat().st_mode) == want, (p, oct(stat.S_IMODE(p.stat().st_mode)), oct(want))


@pytest.mark.slow
def test_two_fits_write_the_same_bytes_with_source_date_epoch(two_fits):
    first, second, _ = two_fits
    a, b = _digests(first), _digests(second)
    assert sorted(a) == sorted(b)
    differ = sorted(f for f in a if a[f] != b[f])
    assert differ in ([], ["report/timings.json"]), differ  # only the wall times may differ
    assert {"params.toml", "report/metrics.json", "report/report.html", "report/summary.md",
            "report/measured_vs_predicted.png", "report/timings.json"} <= set(a)
    doc = tomllib.loads((first / "params.toml").read_text(encoding="utf-8"))
    assert doc["provenance"]["created_utc"] == EPOCH_ISO

    def keys(d: object) -> set[str]:
        return {k for k, v in d.items() for k in (k, *keys(v))} if isinstance(d, dict) else set()

    assert "seconds" not in keys(doc)  # no durations in params.toml
    assert "2023-11-14 22:13:20" in (first / "report" / "report.html").read_text(encoding="utf-8")
    import json

    timings = json.loads((first / "report" / "timings.json").read_text(encoding="utf-8"))
    assert timings["fit_s"] > 0 and timings["grid_s"] >= 0
