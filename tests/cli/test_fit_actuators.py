"""``softarm fit-actuators`` end to end: a synthetic pressure log written as MCAP and CSV with a manifest."""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest

from cli.main import main

# truth of three chambers: gain [kPa/tick], gamma [s], dead time [s]; ambient pressure [kPa]
GAIN = np.array([2.1e-3, 1.4e-3, 1.8e-3])
GAMMA = np.array([0.12, 0.07, 0.2])
DEAD = np.array([0.38, 0.05, 0.22])
AMBIENT = 101.3
NOISE_KPA = 0.004


def closed_step(t: np.ndarray, gamma: float) -> np.ndarray:
    """1/(gamma s + 1)^2 unit step response, written out independently of the code under test."""
    return np.where(t >= 0, 1.0 - (1.0 + t / gamma) * np.exp(-np.maximum(t, 0.0) / gamma), 0.0)


def pressure_log(seed: int = 5, duration: float = 12.0):
    """Random-step commands (50 Hz) through alpha/(gamma s + 1)^2 with dead time, pressures at 100 Hz.

    The response is the superposition of closed-form step responses at the delayed changes.
    """
    from sensing.io.recording import Channel, Recording

    rng = np.random.default_rng(seed)
    t_u = np.arange(0.0, duration, 0.02)
    u = np.zeros((t_u.size, 3))
    for j in range(3):
        edges = np.cumsum(rng.uniform(0.3, 1.2, 60))
        lev = np.concatenate([[0.0], rng.uniform(0.0, 900.0, edges.size)])
        u[:, j] = lev[np.searchsorted(edges, t_u, side="right")]
    t = np.arange(0.0, duration, 0.01)
    y = np.empty((t.size, 3))
    for j in range(3):
        k = np.flatnonzero(np.diff(u[:, j])) + 1
        du = u[k, j] - u[k - 1, j]
        y[:, j] = AMBIENT + GAIN[j] * (u[0, j] + sum(d * closed_step(t - t_u[i] - DEAD[j], GAMMA[j])
                                                     for i, d in zip(k, du)))
    y += rng.normal(scale=NOISE_KPA, size=y.shape)
    ns = lambda s: np.round(s * 1e9).astype(np.int64)  # noqa: E731
    return Recording({
        "/commands": Channel(ns(t_u), u, unit="tick", source="/commands", fields=("c0", "c1", "c2"), kind="command"),
        "/pressure": Channel(ns(t), y, unit="kPa", source="/pressure", fields=("p0", "p1", "p2")),
    })


def manifest():
    from sensing.io.manifest import ActuatorOutputRole, CommandRole, Manifest

    return Manifest(
        commands=tuple(CommandRole(index=j, channel="/commands", field=f"c{j}", unit="tick") for j in range(3)),
        actuator_outputs=tuple(ActuatorOutputRole(index=j, channel="/pressure", field=f"p{j}", quantity="pressure",
                                                  unit="kPa") for j in range(3)),
    )


@pytest.fixture(scope="module")
def log_dir(tmp_path_factory):
    from sensing.io.mcap_io import write_mcap

    d = tmp_path_factory.mktemp("plog")
    (d / "manifest.toml").write_text(manifest().to_toml(), encoding="utf-8")
    write_mcap(pressure_log(), d / "run.mcap")
    return d


def test_fit_actuators_cli_recovers_truth_and_writes_outputs(log_dir, tmp_path, capsys):
    out = tmp_path / "act"
    assert main(["fit-actuators", str(log_dir / "run.mcap"), "--out", str(out), "--no-figures"]) == 0
    cap = capsys.readouterr()
    summary = json.loads(cap.out)
    assert "held-out fit" in cap.err and "in-sample fit" in cap.err
    doc = tomllib.loads((out / "actuators.toml").read_text(encoding="utf-8"))
    assert (out / "report" / "report.html").is_file() and (out / "report" / "metrics.json").is_file()
    for j in range(3):
        a = doc["actuator"][str(j)]
        # 95 % intervals of the fit's own standard errors, widened x1.5: three channels x three
        # parameters at a true 95 % would miss somewhere with probability ~35 % at x1; at x1.5
        # (99.7 % each) the chance of a miss somewhere is ~3 %, and this seed is fixed
        for key, truth in (("gain", GAIN[j]), ("gamma_s", GAMMA[j]), ("dead_time_s", DEAD[j])):
            std = a[key.replace("_s", "") + "_std" + ("_s" if key.endswith("_s") else "")]
            assert abs(a[key] - truth) <= 1.5 * 1.96 * std, (j, key, a[key], truth, std)
        assert a["offset"] == pytest.approx(AMBIENT, abs=0.05)  # 4 Pa noise: ambient to a few Pa
        # noise 4 Pa against pressure swings of ~1 kPa: the true model scores ~99 % held-out
        assert a["held_out_fit_percent"] >= 95.0
        assert a["in_sample_fit_percent"] >= 95.0
    assert summary["held_out_fit_percent"][0] == pytest.approx(doc["actuator"]["0"]["held_out_fit_percent"])
    # refused: existing output without --force, an output over the input folder
    assert main(["fit-actuators", str(log_dir / "run.mcap"), "--out", str(out)]) == 2
    assert "--force" in capsys.readouterr().err
    assert main(["fit-actuators", str(log_dir / "run.mcap"), "--out", str(log_dir), "--force"]) == 2
    assert "input" in capsys.readouterr().err
    assert (log_dir / "run.mcap").is_file()


def test_fit_actuators_reads_csv_and_warns_on_grid_edge(tmp_path, capsys):
    """The same log as CSV; a dead-time grid ending below the slowest chamber's delay is warned about."""
    from sensing.io.tables import write_csv

    d = tmp_path / "csvlog"
    d.mkdir()
    (d / "manifest.toml").write_text(manifest().to_toml(), encoding="utf-8")
    path = write_csv(pressure_log(duration=8.0), d / "run.csv")
    rc = main(["fit-actuators", str(path), "--out", str(tmp_path / "o"), "--dead-time-grid", "0:0.3:16",
               "--no-figures"])
    err = capsys.readouterr().err
    assert rc == 0, err
    # chamber 0 lags 0.38 s: the grid's last point, 0.3 s, is the best it offers
    assert "warning: actuator 0: the best dead time 0.3 s is the largest of dead_time_grid" in err
