"""``softarm train-sensor`` and ``softarm estimate`` end to end on MCAP files written in tmp_path."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from cli.main import main
from sensing.io import read_recording
from sensing.io.mcap_io import write_mcap
from sensing.sensors.export import ESTIMATE_CHANNEL, estimate_recording
from sensing.sensors.sensorarm import SensorArmParams, simulate_sensor_arm

torch.set_num_threads(1)

GEOMETRY = ["--segment-length", "0.1", "--sensor-radius", "0.01"]


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    out = []
    for i, seed in enumerate((21, 22, 23)):
        p = d / f"session{i}.mcap"
        write_mcap(simulate_sensor_arm(None, 20.0, seed=seed), p)
        out.append(p)
    return out


@pytest.fixture(scope="module")
def ridge_model(logs, tmp_path_factory):
    out = tmp_path_factory.mktemp("models") / "ridge"
    code = main(["train-sensor", str(logs[0]), str(logs[1]), "--holdout", str(logs[2]), "--out", str(out),
                 "--model", "ridge", "--block-s", "5", *GEOMETRY])
    assert code == 0
    return out


def test_train_sensor_writes_a_model_folder_and_a_summary(logs, tmp_path, capsys):
    out = tmp_path / "tcn"
    code = main(["train-sensor", str(logs[0]), str(logs[1]), "--holdout", str(logs[2]), "--out", str(out),
                 "--max-epochs", "2", "--block-s", "5", *GEOMETRY])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    summary = json.loads(cap.out)
    assert summary["model"] == "temporal" and summary["split"] == "test"
    assert set(summary["clock_offsets_s"]) == {"session0.mcap", "session1.mcap", "session2.mcap"}
    for name in ("card.json", "weights.npz", "model.pt", "model.onnx", "report/report.md", "report/metrics.json",
                 "report/timeseries.png"):
        assert (out / name).is_file(), name
    card = json.loads((out / "card.json").read_text())
    assert card["model"]["kind"] == "temporal" and card["extra"]["command"] == "train-sensor"
    assert "clock offset session2.mcap" in cap.err
    # no clobbering: the same output again fails (exit 2, one line), --force replaces it
    assert main(["train-sensor", str(logs[0]), "--out", str(out), "--model", "ridge", *GEOMETRY]) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["train-sensor", str(logs[0]), str(logs[1]), "--out", str(out), "--model", "ridge", "--block-s", "5",
                 "--force", *GEOMETRY]) == 0
    assert json.loads((out / "card.json").read_text())["model"]["kind"] == "ridge"


def test_estimate_writes_mcap_and_csv_beside_the_input(ridge_model, logs, tmp_path, capsys):
    log = tmp_path / "new.mcap"
    log.write_bytes(logs[2].read_bytes())
    capsys.readouterr()
    assert main(["estimate", str(ridge_model), str(log)]) == 0
    out = capsys.readouterr().out.split()
    assert out == [str(tmp_path / "new.qhat.mcap"), str(tmp_path / "new.qhat.csv")]
    ref = estimate_recording(ridge_model, read_recording(log))[ESTIMATE_CHANNEL]
    for p in out:  # both files read back (project readers) to the library's estimate
        ch = read_recording(p)[ESTIMATE_CHANNEL]
        np.testing.assert_array_equal(ch.t_ns, ref.t_ns)
        np.testing.assert_array_equal(ch.values, ref.values)  # float64 written exactly (17 digits / CDR)
        assert ch.fields == ref.fields and ch.unit == "m"
    assert main(["estimate", str(ridge_model), str(log)]) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["estimate", str(ridge_model), str(log), "--force"]) == 0


def test_manifest_names_the_roles(logs, tmp_path, capsys):
    # the manifest names sensors and frames only: /truth/tip has no role and stays a possible target
    man = tmp_path / "arm.toml"
    man.write_text('version = 1\nsensors = ["/sensors/raw"]\n[arm]\nn_segments = 3\nlengths_m = [0.1, 0.1, 0.1]\n'
                   'sensor_radius_m = [0.01, 0.01, 0.01]\n'
                   + "".join(f'[frame.{i}]\nchannel = "/tf/seg{i}"\n' for i in (1, 2, 3)))
    out = tmp_path / "m"
    code = main(["train-sensor", str(logs[0]), str(logs[1]), "--manifest", str(man), "--out", str(out),
                 "--model", "ridge", "--block-s", "5", "--target", "configuration", "--target", "/truth/tip",
                 "--no-onnx", "--no-figures"])  # lengths and sensor radii from the manifest
    assert code == 0, capsys.readouterr().err
    card = json.loads((out / "card.json").read_text())
    assert card["inputs"]["channels"] == ["sensor/0"]
    assert card["outputs"]["names"][-3:] == ["/truth/tip:x", "/truth/tip:y", "/truth/tip:z"]
    assert card["outputs"]["geometry"]["length_m"] == [0.1, 0.1, 0.1]
    assert card["outputs"]["geometry"]["radius_m"] == [0.01, 0.01, 0.01]
    log = tmp_path / "x.mcap"
    log.write_bytes(logs[2].read_bytes())
    assert main(["estimate", str(out), str(log), "--manifest", str(man)]) == 0
    for p in (tmp_path / "x.qhat.mcap", tmp_path / "x.qhat.csv"):
        ch = read_recording(p)[ESTIMATE_CHANNEL]
        assert ch.fields[-3:] == ("truth_tip_x", "truth_tip_y", "truth_tip_z") and ch.width == 12


LINEAR_ARM = SensorArmParams(visco_fraction=(0.0, 0.0), play_strain=(0.0, 0.0), saturation_strain=(1e3, 1e3),
                             quadratic=(0.0, 0.0), bend_max_rad=0.3)
"""Instantaneous sensors (the estimated offset is the clock's) and bends up to 0.3 rad."""
CLOCK_S = 0.0831  # every session of this logger: sensor stamp = mocap stamp + 83.1 ms
STEP_S = 0.005  # sensor sample interval (200 Hz)


@pytest.fixture(scope="module")
def one_clock_logs(tmp_path_factory):
    """Three 20-s sessions whose sensor clock is CLOCK_S ahead of the mocap clock."""
    d = tmp_path_factory.mktemp("one_clock")
    out = []
    for i in range(3):
        rec = simulate_sensor_arm(LINEAR_ARM, 20.0, seed=60 + i)
        s = rec["/sensors/raw"]
        shift = round((CLOCK_S - rec.metadata["truth"]["clock_offset_s"]) * 1e9)
        out.append(write_mcap(rec.with_channels({"/sensors/raw": replace(s, t_ns=s.t_ns + shift)}),
                              d / f"run{i}.mcap"))
    return out


def test_a_tip_position_is_a_target_without_a_manifest(one_clock_logs, tmp_path, capsys):
    logs = one_clock_logs
    out = tmp_path / "tip"
    assert main(["train-sensor", str(logs[0]), str(logs[1]), "--out", str(out), "--model", "ridge",
                 "--target", "/truth/tip", "--block-s", "5", "--no-onnx", "--no-figures",
                 "--clock-offset", str(CLOCK_S)]) == 0  # no geometry needed for this target
    log = tmp_path / "new.mcap"
    log.write_bytes(logs[2].read_bytes())
    capsys.readouterr()
    assert main(["estimate", str(out), str(log)]) == 0
    assert "stamped on the mocap clock" in capsys.readouterr().err  # the card's (declared) offset
    for p in (tmp_path / "new.qhat.mcap", tmp_path / "new.qhat.csv"):
        ch = read_recording(p)["/estimate/targets"]
        assert ch.fields == ("truth_tip_x", "truth_tip_y", "truth_tip_z") and ch.unit == "m"
    # against the noiseless tip at the estimates' (mocap-clock) stamps
    tip = read_recording(logs[2])["/truth/tip"].resample(ch.t_ns)
    ok = np.all(np.isfinite(ch.values) & np.isfinite(tip), axis=1)
    nrmse = np.sqrt(np.mean((ch.values[ok] - tip[ok]) ** 2, axis=0)) / tip[ok].std(axis=0)
    # for bends up to 0.3 rad the lateral tip coordinates y, z are nearly linear in the sensors: ridge
    # follows them on the new session (nRMSE 0.04-0.06 measured; 1.0 is predicting the mean); x, along
    # the arm, moves with the squares of the bends, which no linear map follows: only its level is checked
    assert np.all(nrmse[1:] < 0.2), nrmse
    assert abs(np.mean(ch.values[ok, 0]) - np.mean(tip[ok, 0])) < 2 * tip[ok, 0].std()


def test_estimates_are_stamped_on_the_mocap_clock(one_clock_logs, tmp_path, capsys):
    logs = one_clock_logs
    out = tmp_path / "m"
    capsys.readouterr()
    assert main(["train-sensor", str(logs[0]), str(logs[1]), "--holdout", str(logs[2]), "--out", str(out),
                 "--model", "ridge", "--block-s", "5", "--no-onnx", "--no-figures", *GEOMETRY]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["clock_offset_sources"] == {"run0.mcap": "estimated", "run1.mcap": "estimated",
                                               "run2.mcap": "training"}  # never its own targets
    assert summary["clock_offset_s"] == pytest.approx(CLOCK_S, abs=0.2 * STEP_S)  # a fifth of a sample
    assert json.loads((out / "card.json").read_text())["inputs"]["clock_offset_s"] == summary["clock_offset_s"]
    est = tmp_path / "e.mcap"
    assert main(["estimate", str(out), str(logs[2]), "--out", str(est)]) == 0
    assert "stamped on the mocap clock" in capsys.readouterr().err
    rec = read_recording(logs[2])
    raw_t = rec["/sensors/raw"].t_ns
    ch = read_recording(est)[ESTIMATE_CHANNEL]
    # each estimate at the true (mocap-clock) time of its sensor sample, within one sample
    assert np.max(np.abs((ch.t_ns - (raw_t - round(CLOCK_S * 1e9))) * 1e-9)) <= STEP_S
    # and in step with the truth there: no lag beyond a sample (metrics' lag of the rates of change)
    from sensing.sensors.metrics import prediction_lag

    q = rec["/truth/q"].resample(ch.t_ns)
    ok = np.all(np.isfinite(ch.values) & np.isfinite(q), axis=1)
    assert abs(prediction_lag(q[ok], ch.values[ok], STEP_S)[0]) <= STEP_S
    # a declared offset wins over the card's
    assert main(["estimate", str(out), str(logs[2]), "--out", str(est), "--force", "--clock-offset", "0.02"]) == 0
    assert "from the declared" in capsys.readouterr().err
    np.testing.assert_array_equal(read_recording(est)[ESTIMATE_CHANNEL].t_ns, raw_t - 20_000_000)  # integer ns


def test_a_declared_clock_offset_is_used_for_training(one_clock_logs, tmp_path, capsys):
    out = tmp_path / "d"
    capsys.readouterr()
    assert main(["train-sensor", str(one_clock_logs[0]), "--out", str(out), "--model", "ridge", "--block-s", "5",
                 "--no-onnx", "--no-figures", "--clock-offset", str(CLOCK_S), *GEOMETRY]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["clock_offset_sources"] == {"run0.mcap": "declared"}
    assert summary["clock_offsets_s"] == {"run0.mcap": CLOCK_S}  # as given, not estimated
    assert main(["train-sensor", str(one_clock_logs[0]), "--out", str(tmp_path / "z"), "--model", "ridge",
                 "--block-s", "5", "--no-onnx", "--no-figures", "--max-offset", "0", *GEOMETRY]) == 0
    assert json.loads(capsys.readouterr().out)["clock_offsets_s"] == {"run0.mcap": 0.0}  # 0: one clock


def test_bad_input_is_one_line_with_exit_code_2(ridge_model, logs, tmp_path, capsys):
    def err_of(args):
        assert main(args) == 2
        return capsys.readouterr().err

    assert "--model: expected temporal, mlp" in err_of(
        ["train-sensor", str(logs[0]), "--out", str(tmp_path / "a"), "--model", "gru", *GEOMETRY])
    assert "no sensor channel '/kirigami'" in err_of(
        ["train-sensor", str(logs[0]), "--out", str(tmp_path / "b"), "--sensor-topic", "/kirigami", *GEOMETRY])
    assert "--sensor-radius" in err_of(["train-sensor", str(logs[0]), "--out", str(tmp_path / "c"),
                                        "--segment-length", "0.1"])
    rec = read_recording(logs[2])
    s = rec["/sensors/raw"]
    eight = tmp_path / "eight.mcap"
    write_mcap(rec.with_channels({"/sensors/raw": replace(s, values=s.values[:, :8], fields=s.fields[:8])}), eight)
    msg = err_of(["estimate", str(ridge_model), str(eight)])
    assert "8 columns but the model was trained on 12" in msg and len(msg.strip().splitlines()) <= 2
    assert not (tmp_path / "eight.qhat.csv").exists() and not (tmp_path / "eight.qhat.mcap").exists()
    assert "not a sensor model folder" in err_of(["estimate", str(tmp_path), str(logs[2])])
    for p in tmp_path.iterdir():  # failed runs leave no model folder or temporary behind
        assert p.name in {"eight.mcap"}


BUNDLED = Path(__file__).resolve().parents[2] / "datasets" / "sensorarm"


@pytest.fixture(scope="module")
def bundled_model(tmp_path_factory):
    """Ridge on the two bundled training sessions (100 Hz sensors, in V)."""
    out = tmp_path_factory.mktemp("bundled") / "ridge"
    code = main(["train-sensor", str(BUNDLED / "train_a.mcap"), str(BUNDLED / "train_b.mcap"), "--out", str(out),
                 "--model", "ridge", "--block-s", "5", "--no-onnx", *GEOMETRY])
    assert code == 0
    return out


def _bundled_test(tmp_path, factor=1.0):
    """The bundled test session with its sensor values multiplied by ``factor`` (1000: V written as mV)."""
    rec = read_recording(BUNDLED / "test.mcap")
    s = rec["/sensors/raw"]
    p = tmp_path / f"test_x{factor:g}.mcap"
    write_mcap(rec.with_channels({"/sensors/raw": replace(s, values=s.values * factor)}), p)
    return p


def test_estimate_warns_once_about_sensors_in_millivolts(bundled_model, tmp_path, capsys):
    fields = json.loads((bundled_model / "card.json").read_text())["inputs"]["fields"]
    capsys.readouterr()
    assert main(["estimate", str(bundled_model), str(_bundled_test(tmp_path))]) == 0
    assert "warning" not in capsys.readouterr().err  # the unscaled session looks like the training
    mv = _bundled_test(tmp_path, 1000.0)
    assert main(["estimate", str(bundled_model), str(mv)]) == 0
    warn = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("warning:")]
    assert len(warn) == 1, warn
    assert f"sensor columns {', '.join(fields)} (12 of 12)" in warn[0]
    assert "unit (V or mV)" in warn[0] and "channel order" in warn[0] and "recalibrated" in warn[0]
    # the spreads of the test and training sessions differ by up to 4x per column: x1000 stays above 200x
    ratios = [float(v) for v in re.search(r"spread ([\d.e+]+) to ([\d.e+]+)x", warn[0]).groups()]
    assert 200 < ratios[0] <= ratios[1] < 5000


def test_estimate_strict_refuses_sensors_in_millivolts(bundled_model, tmp_path, capsys):
    mv = _bundled_test(tmp_path, 1000.0)
    capsys.readouterr()
    assert main(["estimate", str(bundled_model), str(mv), "--strict"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if not ln.startswith("reading ")]
    assert len(err) == 1 and err[0].startswith(f"error: {mv.name}: sensor columns "), err
    assert not list(tmp_path.glob("*.qhat.*"))  # refused before anything was written
    assert main(["estimate", str(bundled_model), str(_bundled_test(tmp_path)), "--strict"]) == 0


def test_estimate_with_an_older_model_says_the_check_was_skipped(bundled_model, tmp_path, capsys):
    old = tmp_path / "old"
    shutil.copytree(bundled_model, old)
    card = json.loads((old / "card.json").read_text())
    del card["training_data"]["input_statistics"]  # as written before the statistics were recorded
    (old / "card.json").write_text(json.dumps(card))
    capsys.readouterr()
    assert main(["estimate", str(old), str(_bundled_test(tmp_path, 1000.0)), "--strict"]) == 0
    warn = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("warning:")]
    assert len(warn) == 1 and "was skipped" in warn[0], warn


def test_estimate_shows_a_read_warning_once(bundled_model, tmp_path, capsys):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes((BUNDLED / "test.mcap").read_bytes()[:-50])  # data intact, summary damaged
    capsys.readouterr()
    assert main(["estimate", str(bundled_model), str(cut)]) == 0
    warn = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("warning:")]
    assert len(warn) == 1 and "summary section is damaged" in warn[0], warn


def _tree_bytes(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_train_sensor_and_estimate_are_byte_reproducible(logs, tmp_path):
    # Same inputs, settings and SOURCE_DATE_EPOCH, two separate processes (as two runs of the command):
    # the same bytes in every file but the wall-time record.
    env = {**os.environ, "SOURCE_DATE_EPOCH": "1700000000", "OMP_NUM_THREADS": "1"}
    trees, estimates = [], []
    for k in range(2):
        out, est = tmp_path / f"model{k}", tmp_path / f"est{k}.mcap"
        script = ("import sys, torch; torch.set_num_threads(1); from cli.main import main; "
                  f"sys.exit(main({['train-sensor', str(logs[0]), str(logs[1]), '--holdout', str(logs[2]), '--out', str(out), '--model', 'ridge', '--block-s', '5', '--no-onnx', *GEOMETRY]!r}) "
                  f"or main({['estimate', str(out), str(logs[2]), '--out', str(est)]!r}))")
        run = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600,
                             cwd=Path(__file__).resolve().parents[2])
        assert run.returncode == 0, run.stderr[-2000:]
        trees.append(_tree_bytes(out))
        estimates.append((est.read_bytes(), est.with_suffix(".csv").read_bytes()))
    # the TorchScript archive is checked here; the ONNX export (seconds per run) is left out to keep
    # the test cheap
    assert {"report/timings.json", "model.pt", "card.json"} <= set(trees[0])
    timings = [t.pop("report/timings.json") for t in trees]
    assert set(trees[0]) == set(trees[1])
    assert [n for n in trees[0] if trees[0][n] != trees[1][n]] == []
    assert json.loads(timings[0])["training_s"] > 0
    assert estimates[0] == estimates[1]
    card = json.loads(trees[0]["card.json"])
    assert card["created_utc"] == "2023-11-14T22:13:20Z"  # 1700000000 s after 1970-01-01T00:00:00Z


def test_torchscript_archive_id_is_derived_from_its_content(tmp_path):
    from sensing.sensors.export import _stable_serialization_id

    class Twice(torch.nn.Module):
        def forward(self, x):
            return 2 * x

    paths = []
    for k in range(2):
        p = tmp_path / f"run{k}" / "m.pt"  # the archive's root folder is named after the file
        p.parent.mkdir()
        torch.jit.save(torch.jit.script(Twice()), str(p))
        paths.append(p)
    raw = [p.read_bytes() for p in paths]
    for p in paths:
        _stable_serialization_id(p)
    with zipfile.ZipFile(paths[0]) as z:
        assert z.testzip() is None  # every CRC-32 (local header, descriptor, directory) matches the new bytes
    assert paths[0].read_bytes() == paths[1].read_bytes()
    assert len(paths[0].read_bytes()) == len(raw[0])  # rewritten in place: the layout is unchanged
    x = torch.arange(3.0)
    assert torch.equal(torch.jit.load(str(paths[0]))(x), 2 * x)
