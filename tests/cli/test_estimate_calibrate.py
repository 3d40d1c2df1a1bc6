"""``train-sensor --session-calibration`` and ``estimate --calibrate / --calibrate-rest`` on remounted sensors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cli.main import main
from sensing.io.mcap_io import write_mcap
from sensing.io.tables import read_csv
from sensing.sensors.sensorarm import SensorArmParams
from sensing.sensors.synthetic_sessions import SessionParams, session_set

torch.set_num_threads(1)

GEOMETRY = ["--segment-length", "0.1", "--sensor-radius", "0.01"]


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    """Four training sessions and a new one of a one-segment arm, every one with its own sensor calibration."""
    d = tmp_path_factory.mktemp("sessions")
    sets = session_set(SessionParams(arm=SensorArmParams(n_segments=1), flip_probability=0.25), n_train=4,
                       n_test=1, duration_s=24.0, seed=3)
    paths = {}
    for name, rec in {**sets.train, **sets.test}.items():
        paths[name] = d / f"{name}.mcap"
        write_mcap(rec, paths[name])
    return paths


@pytest.fixture(scope="module")
def model(sessions, tmp_path_factory):
    out = tmp_path_factory.mktemp("models") / "ridge"
    train = [str(p) for k, p in sessions.items() if k.startswith("train")]
    code = main(["train-sensor", *train, "--holdout", str(sessions["test00"]), "--out", str(out), "--model", "ridge",
                 "--session-calibration", "--block-s", "5", "--no-onnx", "--no-figures", *GEOMETRY])
    assert code == 0
    return out


def _warnings(err: str) -> list[str]:
    return [ln for ln in err.splitlines() if ln.startswith("warning:")]


def test_the_card_keeps_the_training_space_and_the_holdout_is_scored_after_its_calibration(model, capsys):
    card = json.loads((model / "card.json").read_text())
    sc = card["session_calibration"]
    assert set(sc["training_maps"]) == {f"train0{i}.mcap" for i in range(4)}
    assert set(sc["holdout_maps"]) == {"test00.mcap"} and sc["calibration_s"] == 10.0
    assert sc["raw_unit"] == "V" and "calibrated channels" in card["inputs"]["layout"]
    blocks = card["training_data"]["settings"]
    assert blocks["session_calibration"]["calibration_s"] == 10.0
    # the training recordings aligned on the true clock by the lag model (the default), so the maps were
    # fitted against targets delayed by the sensors' lag; the lag model takes out at most 100 ms
    assert blocks["clock_method"] == "lag-model"
    assert 0.0 < sc["map_delay_s"] < 0.1


def test_a_mocap_stretch_calibrates_and_can_be_saved_and_reused(model, sessions, tmp_path, capsys):
    new = sessions["test00"]
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    cal = tmp_path / "cal.json"
    capsys.readouterr()
    assert main(["estimate", str(model), str(new), "--calibrate", f"{new}:0:10", "--save-calibration", str(cal),
                 "--out", str(a)]) == 0
    err = capsys.readouterr().err
    assert "calibrated on test00.mcap 0-10 s with mocap" in err and _warnings(err) == [], err
    saved = json.loads(cal.read_text())
    assert saved["method"] == "mocap" and saved["quality"]["span_s"] == [0.0, 10.0]
    q = saved["quality"]
    assert q["clock_method"] == "lag-model" and q["clock_offset_method"] == "lag model"
    # cross-correlation alone on the same stretch: its alignment is the lag-model offset plus the lag
    # that was taken out (the delay of the lag model's map targets), and its map's targets are not delayed
    xc = tmp_path / "xc.json"
    assert main(["estimate", str(model), str(new), "--calibrate", f"{new}:0:10", "--clock-method", "xcorr",
                 "--save-calibration", str(xc), "--out", str(tmp_path / "xc.mcap")]) == 0
    assert "by cross-correlation" in capsys.readouterr().err
    qx = json.loads(xc.read_text())["quality"]
    assert qx["clock_method"] == "xcorr" and qx["target_delay_s"] == 0.0
    assert qx["clock_offset_s"] == pytest.approx(q["clock_offset_s"] + q["target_delay_s"], abs=1e-6)  # float sums
    assert main(["estimate", str(model), str(new), "--calibrate", str(cal), "--out", str(b)]) == 0
    # the same map from the file: the same estimate (CSV round trip of the same float64 values)
    qa, qb = read_csv(a.with_suffix(".csv")), read_csv(b.with_suffix(".csv"))
    ca, cb = next(iter(qa.channels.values())), next(iter(qb.channels.values()))
    np.testing.assert_allclose(cb.values, ca.values, rtol=1e-9, equal_nan=True)


def test_an_uncalibrated_session_is_named_channel_by_channel_and_refused_with_strict(model, sessions, tmp_path,
                                                                                    capsys):
    new = sessions["test00"]
    capsys.readouterr()
    assert main(["estimate", str(model), str(new), "--out", str(tmp_path / "u.mcap")]) == 0
    warn = _warnings(capsys.readouterr().err)
    assert len(warn) == 1, warn
    assert "disagree with the other channels beyond what the model saw" in warn[0]
    assert "not calibrated" in warn[0] and "--calibrate" in warn[0]
    assert main(["estimate", str(model), str(new), "--strict", "--out", str(tmp_path / "s.mcap")]) == 2
    assert not (tmp_path / "s.mcap").exists()


def test_a_straight_pose_calibrates_the_offsets_only(model, sessions, tmp_path, capsys):
    new = sessions["test00"]
    capsys.readouterr()
    assert main(["estimate", str(model), str(new), "--calibrate-rest", "0.2:2.8", "--out", str(tmp_path / "r.mcap")]) == 0
    err = capsys.readouterr().err
    assert "calibrated the offsets on the straight pose 0.2-2.8 s" in err
    for w in _warnings(err):  # where gains changed, the warning says that only offsets were calibrated
        assert "gives the offsets only" in w
    assert main(["estimate", str(model), str(new), "--calibrate-rest", "0:20", "--out", str(tmp_path / "m.mcap")]) == 2
    assert "move during the rest stretch" in capsys.readouterr().err


def test_calibration_options_are_checked(model, sessions, tmp_path, capsys):
    new = sessions["test00"]
    assert main(["estimate", str(model), str(new), "--calibrate", f"{new}:0:10", "--calibrate-rest", "0:2",
                 "--out", str(tmp_path / "x.mcap")]) == 2
    assert "give one" in capsys.readouterr().err
    assert main(["estimate", str(model), str(new), "--calibrate-rest", "3:1", "--out", str(tmp_path / "y.mcap")]) == 2
    assert "0 <= T0 < T1" in capsys.readouterr().err
    assert main(["estimate", str(model), str(new), "--calibrate", f"{new}:0:10", "--clock-method", "peak",
                 "--out", str(tmp_path / "p.mcap")]) == 2
    assert "--clock-method: expected lag-model or xcorr, got 'peak'" in capsys.readouterr().err
    assert main(["train-sensor", str(sessions["train00"]), "--out", str(tmp_path / "p"), "--clock-method", "peak",
                 *GEOMETRY]) == 2
    assert "--clock-method: expected lag-model or xcorr, got 'peak'" in capsys.readouterr().err
    raw = tmp_path / "raw"
    assert main(["train-sensor", str(sessions["train00"]), str(sessions["train01"]), "--out", str(raw), "--model",
                 "lagged-ridge", "--block-s", "5", "--no-onnx", "--no-figures", *GEOMETRY]) == 0
    assert json.loads((raw / "card.json").read_text())["model"]["kind"] == "lagged-ridge"
    capsys.readouterr()
    assert main(["estimate", str(raw), str(new), "--calibrate-rest", "0.2:2.8", "--out", str(tmp_path / "z.mcap")]) == 2
    assert "without session calibration" in capsys.readouterr().err
