"""``softarm train-sensor`` and ``softarm estimate`` end to end on MCAP files written in tmp_path."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from cli.main import main
from sensing.io import read_recording
from sensing.io.mcap_io import write_mcap
from sensing.sensor_export import ESTIMATE_CHANNEL, estimate_recording
from sensing.sensorarm import simulate_sensor_arm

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
    man = tmp_path / "arm.toml"
    man.write_text('version = 1\nsensors = ["/sensors/raw"]\n[arm]\nn_segments = 3\nlengths_m = [0.1, 0.1, 0.1]\n'
                   'sensor_radius_m = [0.01, 0.01, 0.01]\n'
                   + "".join(f'[frame.{i}]\nchannel = "/tf/seg{i}"\n' for i in (1, 2, 3)))
    out = tmp_path / "m"
    code = main(["train-sensor", str(logs[0]), str(logs[1]), "--manifest", str(man), "--out", str(out),
                 "--model", "ridge", "--block-s", "5"])  # lengths and sensor radii from the manifest
    assert code == 0, capsys.readouterr().err
    card = json.loads((out / "card.json").read_text())
    assert card["inputs"]["channels"] == ["sensor/0"]
    assert card["outputs"]["geometry"]["length_m"] == [0.1, 0.1, 0.1]
    assert card["outputs"]["geometry"]["radius_m"] == [0.01, 0.01, 0.01]
    log = tmp_path / "x.mcap"
    log.write_bytes(logs[2].read_bytes())
    assert main(["estimate", str(out), str(log), "--manifest", str(man)]) == 0


def test_bad_input_is_one_line_with_exit_code_2(ridge_model, logs, tmp_path, capsys):
    def err_of(args):
        assert main(args) == 2
        return capsys.readouterr().err

    assert "expected temporal, mlp or ridge" in err_of(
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
