"""``softarm estimate``: estimates stamped on the mocap clock with the calibration stretch's offset, a
declared offset (0 included) or the card's (``train-sensor --max-offset 0``)."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch

from cli.main import main
from sensing.io import read_recording
from sensing.io.mcap_io import write_mcap
from sensing.sensors.sensorarm import SensorArmParams
from sensing.sensors.synthetic_sessions import SessionParams, session_set

torch.set_num_threads(1)

GEOMETRY = ["--segment-length", "0.1", "--sensor-radius", "0.01"]


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    """Three training sessions and a new one of a one-segment arm, each with its own sensor clock."""
    d = tmp_path_factory.mktemp("clock_sessions")
    sets = session_set(SessionParams(arm=SensorArmParams(n_segments=1)), n_train=3, n_test=1, duration_s=24.0,
                       seed=5)
    paths, truth = {}, {}
    for name, rec in {**sets.train, **sets.test}.items():
        paths[name] = d / f"{name}.mcap"
        truth[name] = rec.metadata["truth"]["clock_offset_s"]
        write_mcap(rec, paths[name])
    return paths, truth


@pytest.fixture(scope="module")
def model(sessions, tmp_path_factory):
    paths, _ = sessions
    out = tmp_path_factory.mktemp("clock_models") / "ridge"
    train = [str(p) for k, p in paths.items() if k.startswith("train")]
    assert main(["train-sensor", *train, "--holdout", str(paths["test00"]), "--out", str(out), "--model", "ridge",
                 "--session-calibration", "--block-s", "5", "--no-onnx", "--no-figures", *GEOMETRY]) == 0
    return out


def _stamps(path) -> np.ndarray:
    return next(iter(read_recording(path).channels.values())).t_ns


def test_the_calibration_stretch_offset_stamps_the_estimates(model, sessions, tmp_path, capsys):
    paths, truth = sessions
    new = paths["test00"]
    cal = tmp_path / "cal.json"
    capsys.readouterr()
    assert main(["estimate", str(model), str(new), "--calibrate", f"{new}:0:10", "--save-calibration", str(cal),
                 "--out", str(tmp_path / "a.mcap")]) == 0
    err = capsys.readouterr().err
    offset = json.loads(cal.read_text())["quality"]["clock_offset_s"]
    assert re.search(r"stamped on the mocap clock: sensor stamps minus the clock offset [+-]\d+\.\d+ ms \(from the "
                     r"calibration stretch\)", err), err
    sensor = read_recording(new)["/sensors/raw"].t_ns
    out = _stamps(tmp_path / "a.mcap")
    # every estimate at its sensor stamp minus the stretch's offset (rounded to the nanosecond)
    np.testing.assert_allclose(out - (sensor[: out.size] - round(offset * 1e9)), 0, atol=1)
    # the stretch's offset is this session's clock: within 40 ms of the truth, where the other
    # sessions' clocks are 20-300 ms off (the cross-correlation includes the sensors' own delay,
    # 12-28 ms on the benchmark's sessions: benchmarks/sensor_clock.py)
    assert offset == pytest.approx(truth["test00"], abs=40e-3)
    meta = read_recording(tmp_path / "a.mcap").metadata
    info = meta.get("estimate") or meta.get("metadata", {}).get("estimate")
    if info is not None:  # the writer keeps the estimate's metadata
        assert info["clock_offset_from"] == "calibration stretch"
    # the saved calibration carries the offset to other recordings of the session
    capsys.readouterr()
    assert main(["estimate", str(model), str(new), "--calibrate", str(cal), "--out", str(tmp_path / "b.mcap")]) == 0
    assert "(from the calibration stretch)" in capsys.readouterr().err
    np.testing.assert_array_equal(_stamps(tmp_path / "b.mcap"), out)


def test_a_declared_offset_wins_and_zero_means_one_clock(model, sessions, tmp_path, capsys):
    paths, _ = sessions
    new = paths["test00"]
    capsys.readouterr()
    assert main(["estimate", str(model), str(new), "--calibrate", f"{new}:0:10", "--clock-offset", "0",
                 "--out", str(tmp_path / "z.mcap")]) == 0
    assert "minus the clock offset +0.00 ms (from the declared)" in capsys.readouterr().err
    sensor = read_recording(new)["/sensors/raw"].t_ns
    out = _stamps(tmp_path / "z.mcap")
    np.testing.assert_array_equal(out, sensor[: out.size])  # offset 0: the sensor stamps as they are


def test_max_offset_zero_declares_one_clock_for_training_and_estimates(sessions, tmp_path, capsys):
    paths, _ = sessions
    raw = tmp_path / "one_clock"
    capsys.readouterr()
    assert main(["train-sensor", str(paths["train00"]), str(paths["train01"]), "--out", str(raw), "--model", "ridge",
                 "--max-offset", "0", "--block-s", "5", "--no-onnx", "--no-figures", *GEOMETRY]) == 0
    err = capsys.readouterr().err
    assert "clock offset train00.mcap: +0.00 ms (declared)" in err, err
    card = json.loads((raw / "card.json").read_text())
    assert card["inputs"]["clock_offset_s"] == 0.0
    assert main(["estimate", str(raw), str(paths["test00"]), "--out", str(tmp_path / "m.mcap")]) == 0
    assert "+0.00 ms (from the model card)" in capsys.readouterr().err
