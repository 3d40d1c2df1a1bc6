"""``softarm observe`` end to end on a simulated contact recording written in the lab formats."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from cli.main import main
from sensing.contact.scenario import simulate_scenario, wall_and_pulses, write_scenario
from sensing.io import read_recording
from sysid.model.params import Actuation, ArmParams, arm_001


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    """A 17 s scenario of 001 (5 s free, then wall, pulse, wall, pulse), as MCAP + CSV + manifest.

    Periods of 6 s keep each pulse 0.5 s clear of the arm's swing away from the wall, and the pulses
    (0.5-0.8 N) stand above the residual noise of the causal state estimate the detector uses.
    """
    root = tmp_path_factory.mktemp("observe")
    run = simulate_scenario(wall_and_pulses(arm_001(), duration_s=17.0, period_s=6.0, pulse_force=(0.5, 0.8),
                                            seed=3))
    files = write_scenario(run, root / "scenario")
    return root, files, run


def _matches(events, truth):
    """For every true contact the overlapping event that starts nearest to it (None if missed)."""
    out = []
    for c in truth:
        hit = [e for e in events if e["start_s"] <= c["end_s"] + 0.1 and e["end_s"] >= c["start_s"]]
        out.append(min(hit, key=lambda e: abs(e["start_s"] - c["start_s"])) if hit else None)
    return out


def test_observe_writes_residuals_events_and_thresholds(scenario, capsys):
    root, files, run = scenario
    out = root / "out"
    rc = main(["observe", str(files["params"]), str(files["mcap"]), "--manifest", str(files["manifest"]),
               "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert {p.name for p in out.iterdir()} == {"residuals.mcap", "residuals.csv", "events.csv", "events.json",
                                              "thresholds.json"}
    doc = json.loads((out / "events.json").read_text())
    truth = json.loads(files["truth"].read_text())["events"]
    assert doc["segment_numbering"].startswith("1-based")
    # with the true params every true contact is found, the tip's wall contacts on their segment; the
    # pulses act at segment ends, on a joint, where the model-based isolation may rightly answer
    # "undecidable" (events.json and the truth both number segments from 1)
    for c, e in zip(truth, _matches(doc["events"], truth)):
        assert e is not None, c
        assert abs(e["start_s"] - c["start_s"]) < 0.25
        if c["kind"] == "wall":
            assert e["segment"] == c["segment"] and e["isolation"] == "decided"
            assert e["runner_up_segment"] != e["segment"] and e["margin"] >= 10
        else:
            assert e["segment"] == c["segment"] or e["isolation"] == "undecidable"
    assert f"{len(doc['events'])} contact events" in captured.out
    assert doc["provenance"]["inputs"]["recording"]["sha256"] == __import__("sysid").fileio.sha256_file(files["mcap"])
    assert doc["settings"]["observer"] == "momentum" and doc["thresholds"]["method"] == "chi2"
    # events.csv holds the same events
    with open(out / "events.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["segment"]) for r in rows] == [e["segment"] for e in doc["events"]]
    assert float(rows[0]["peak_fx_N"]) == doc["events"][0]["peak_force_N"][0]  # repr: exact
    # the residual channels read back from both formats through the project's readers
    res_m = read_recording(out / "residuals.mcap")
    res_c = read_recording(out / "residuals.csv")
    tau = res_m["observer/tau_ext"]
    assert tau.values.shape[1] == 5 and tau.unit == "N m"
    np.testing.assert_array_equal(res_c["observer/tau_ext"].values, tau.values)
    active = res_m["contact/active"].values[:, 0]
    seg = res_m["contact/segment"].values[:, 0]
    assert set(np.unique(seg[active == 1])) <= {1, 2, 3, 4, 5}  # 1-based, as in events.json
    assert np.all(seg[active == 0] == 0)
    assert np.all(np.isnan(res_m["contact/force"].values[active == 0]))
    # one message per event on contact/events, stamped at its start: segment, runner-up and margin
    ev = res_m["contact/events"]
    assert ev.values.shape == (len(doc["events"]), 11)
    np.testing.assert_array_equal(ev.values[:, 0], [e["segment"] for e in doc["events"]])
    np.testing.assert_array_equal(ev.values[:, 1], [e["runner_up_segment"] or 0 for e in doc["events"]])
    assert set(res_m["contact/statistic"].fields) == {"d", "on", "off"}


def test_csv_recording_gives_the_same_events_and_thresholds_can_be_reused(scenario):
    root, files, _ = scenario
    a, b = root / "from_mcap", root / "from_csv"
    base = ["--manifest", str(files["manifest"])]
    assert main(["observe", str(files["params"]), str(files["mcap"]), *base, "--out", str(a)]) == 0
    assert main(["observe", str(files["params"]), str(files["csv"]), *base, "--out", str(b)]) == 0
    ev_a = json.loads((a / "events.json").read_text())["events"]
    ev_b = json.loads((b / "events.json").read_text())["events"]
    assert ev_a == ev_b  # the two writers store the same float64 samples
    c = root / "reused"
    assert main(["observe", str(files["params"]), str(files["mcap"]), *base, "--out", str(c),
                 "--thresholds", str(a / "thresholds.json")]) == 0
    assert json.loads((c / "events.json").read_text())["events"] == ev_a


def test_outputs_are_never_clobbered(scenario, capsys):
    root, files, _ = scenario
    out = root / "twice"
    args = ["observe", str(files["params"]), str(files["mcap"]), "--manifest", str(files["manifest"]),
            "--out", str(out)]
    assert main(args) == 0
    stamp = (out / "events.json").stat().st_mtime_ns
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "exists" in err and "--force" in err
    assert (out / "events.json").stat().st_mtime_ns == stamp
    assert main([*args, "--force"]) == 0


def test_missing_params_is_a_clear_error(scenario, capsys):
    root, files, _ = scenario
    rc = main(["observe", str(root / "nope.toml"), str(files["mcap"]), "--manifest", str(files["manifest"]),
               "--out", str(root / "x1")])
    assert rc == 2
    assert "no such params file" in capsys.readouterr().err
    assert not (root / "x1").exists()


def test_params_for_another_arm_is_a_clear_error(scenario, capsys):
    root, files, _ = scenario
    three = ArmParams(n_segments=3, lengths=0.063, masses=0.034, stiffness=0.56, damping=0.1,
                      actuation=Actuation(kind="segment_torque", gain=[2e-4] * 3, gamma=[0.1] * 3))
    path = root / "three.toml"
    path.write_text(three.to_toml(), encoding="utf-8")
    rc = main(["observe", str(path), str(files["mcap"]), "--manifest", str(files["manifest"]),
               "--out", str(root / "x2")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "params describe 3" in err and "for this arm" in err
    assert not (root / "x2").exists()


def test_recording_without_commands_is_a_clear_error(scenario, capsys, tmp_path):
    root, files, _ = scenario
    manifest = files["manifest"].read_text()
    frames_only = "\n".join(line for line in manifest.split("\n\n") if not line.lstrip().startswith("[command."))
    path = tmp_path / "frames_only.toml"
    path.write_text(frames_only, encoding="utf-8")
    rc = main(["observe", str(files["params"]), str(files["mcap"]), "--manifest", str(path),
               "--out", str(tmp_path / "x3")])
    assert rc == 2
    assert "no actuator commands" in capsys.readouterr().err
    assert not (tmp_path / "x3").exists()


def test_bad_options_are_clear_errors(scenario, capsys):
    root, files, _ = scenario
    base = ["observe", str(files["params"]), str(files["mcap"]), "--manifest", str(files["manifest"])]
    assert main([*base, "--out", str(root / "x4"), "--free", "five"]) == 2
    assert "START:END" in capsys.readouterr().err
    assert main([*base, "--out", str(root / "x5"), "--free", "0:5", "--thresholds", "t.json"]) == 2
    assert "only one of" in capsys.readouterr().err
    assert main([*base, "--out", str(root / "x6"), "--observer", "kalman"]) == 2
    assert "momentum" in capsys.readouterr().err


def test_cusum_start_rule_from_the_command_line(scenario, capsys):
    root, files, _ = scenario
    out = root / "cusum"
    rc = main(["observe", str(files["params"]), str(files["mcap"]), "--manifest", str(files["manifest"]),
               "--out", str(out), "--change", "cusum"])
    assert rc == 0, capsys.readouterr().err
    doc = json.loads((out / "events.json").read_text())
    assert doc["settings"]["detect"]["change"] == "cusum"
    assert doc["settings"]["detect"]["cusum_threshold"] > 0  # armed on the 5-s free window
    truth = json.loads(files["truth"].read_text())["events"]
    # the same contacts as the chi-square rule's test: each inside an event that starts no later than
    # 0.25 s after it (the CUSUM also sums the slow drift of the model error in free motion, so an
    # event may start before the contact and run into it: the benchmark counts such starts as false)
    for c, e in zip(truth, _matches(doc["events"], truth)):
        assert e is not None, c
        assert e["start_s"] - c["start_s"] < 0.25
    base = ["observe", str(files["params"]), str(files["mcap"]), "--manifest", str(files["manifest"])]
    assert main([*base, "--out", str(root / "c1"), "--change", "glr"]) == 2
    assert "chi2 or cusum" in capsys.readouterr().err
    assert main([*base, "--out", str(root / "c2"), "--change", "cusum", "--method", "max"]) == 2
    assert "--method chi2" in capsys.readouterr().err
