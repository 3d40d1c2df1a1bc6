"""``softarm fit-actuators --models``: candidates reported, the chosen one written, the arm fit's file intact.

A chamber that fills with 0.05 s and vents with 0.3 s: its double pole takes the fill constant
while the command lies above the first stage and the vent constant below, integrated with
fixed-step Runge-Kutta (1 ms) independently of the code under test.
"""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest

from cli.main import main

G_FILL, G_VENT, DEAD, KPA_PER_TICK, AMBIENT = 0.05, 0.3, 0.06, 0.05, 101.3


def valve_log(seed: int = 12, duration: float = 24.0):
    """Random steps (50 Hz) through fill/vent double poles, integrated in 1-ms RK4 steps; pressures at 100 Hz."""
    from sensing.io.recording import Channel, Recording

    rng = np.random.default_rng(seed)
    t_u = np.arange(0.0, duration, 0.02)
    edges = np.cumsum(rng.uniform(0.4, 1.2, 80))
    u = np.concatenate([[0.0], rng.uniform(0.0, 900.0, edges.size)])[np.searchsorted(edges, t_u, side="right")]
    dt = 1e-3
    n = int(round(duration / dt))
    grid = np.arange(n) * dt
    v = u[np.clip(np.searchsorted(t_u + DEAD, grid + 1e-9, side="right") - 1, 0, None)]
    v[grid < DEAD] = u[0]
    x1 = x2 = 0.0
    x = np.empty(n)
    for i in range(n):
        x[i] = x2
        tau = G_FILL if v[i] > x1 else G_VENT
        # RK4 on tau x1' = v - x1, tau x2' = x1 - x2 with v held over the step
        k1 = ((v[i] - x1) / tau, (x1 - x2) / tau)
        a1 = x1 + 0.5 * dt * k1[0]
        k2 = ((v[i] - a1) / tau, (a1 - (x2 + 0.5 * dt * k1[1])) / tau)
        b1 = x1 + 0.5 * dt * k2[0]
        k3 = ((v[i] - b1) / tau, (b1 - (x2 + 0.5 * dt * k2[1])) / tau)
        c1 = x1 + dt * k3[0]
        k4 = ((v[i] - c1) / tau, (c1 - (x2 + dt * k3[1])) / tau)
        x1 += dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        x2 += dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    t = np.arange(0.0, duration, 0.01)
    y = AMBIENT + KPA_PER_TICK * x[np.round(t / dt).astype(int)] + rng.normal(scale=0.05, size=t.size)
    ns = lambda s: np.round(s * 1e9).astype(np.int64)  # noqa: E731
    return Recording({
        "/commands": Channel(ns(t_u), u[:, None], unit="tick", source="/commands", fields=("c0",), kind="command"),
        "/pressure": Channel(ns(t), y[:, None], unit="kPa", source="/pressure", fields=("p0",)),
    })


@pytest.fixture(scope="module")
def valve_dir(tmp_path_factory):
    from sensing.io.manifest import ActuatorOutputRole, CommandRole, Manifest
    from sensing.io.mcap_io import write_mcap

    d = tmp_path_factory.mktemp("valve")
    man = Manifest(commands=(CommandRole(index=0, channel="/commands", field="c0", unit="tick"),),
                   actuator_outputs=(ActuatorOutputRole(index=0, channel="/pressure", field="p0", quantity="pressure",
                                                        unit="kPa"),))
    (d / "manifest.toml").write_text(man.to_toml(), encoding="utf-8")
    write_mcap(valve_log(), d / "run.mcap")
    return d


def test_candidates_reported_chosen_by_held_out_fit_and_file_still_read_by_the_arm_fit(valve_dir, tmp_path, capsys):
    from sensing.pipeline.actuators import read_actuator_models, read_actuators_toml

    out = tmp_path / "act"
    assert main(["fit-actuators", str(valve_dir / "run.mcap"), "--out", str(out), "--no-figures",
                 "--models", "all"]) == 0
    cap = capsys.readouterr()
    summary = json.loads(cap.out)
    for kind in ("linear", "asymmetric", "saturating", "hammerstein"):
        assert f"candidate {kind}: in-sample fit" in cap.err
        assert set(summary["candidates"][0][kind]) >= {"in_sample_fit_percent", "held_out_fit_percent"}
    assert "<- chosen" in cap.err
    # the chamber fills six times faster than it vents: the asymmetric model wins held-out
    assert summary["chosen_model"] == ["asymmetric"]
    c = summary["candidates"][0]
    assert c["asymmetric"]["held_out_fit_percent"] > c["linear"]["held_out_fit_percent"] + 2.0
    doc = tomllib.loads((out / "actuators.toml").read_text(encoding="utf-8"))
    a = doc["actuator"]["0"]
    assert a["chosen_model"] == "asymmetric" and set(a["models"]) == set(c)
    # the top-level keys are the linear candidate's: what the arm fit holds
    assert a["gamma_s"] == pytest.approx(a["models"]["linear"]["gamma_rise_s"], rel=1e-12)
    assert a["dead_time_s"] == pytest.approx(a["models"]["linear"]["dead_time_s"], rel=1e-12)
    held = read_actuators_toml(out / "actuators.toml", 1)
    assert held.fit.gamma[0] == pytest.approx(a["gamma_s"], rel=1e-12)
    # the chosen model read back: fill and vent constants near the truth (50 Pa noise on 45-kPa swings)
    models, chosen = read_actuator_models(out / "actuators.toml")
    m = models[0][chosen[0]]
    assert m.gamma_rise == pytest.approx(G_FILL, rel=0.1) and m.gamma_fall == pytest.approx(G_VENT, rel=0.1)
    assert "Candidate models" in (out / "report" / "report.html").read_text(encoding="utf-8")


def test_bad_model_list_is_refused(valve_dir, tmp_path, capsys):
    rc = main(["fit-actuators", str(valve_dir / "run.mcap"), "--out", str(tmp_path / "o"), "--models", "spline"])
    assert rc == 2
    assert "expected a comma-separated list" in capsys.readouterr().err


def test_without_a_held_out_part_the_linear_model_is_kept(valve_dir, tmp_path, capsys):
    """--holdout-fraction 0: nothing to choose by, so the linear model stays chosen and no held-out score is written."""
    out = tmp_path / "o"
    rc = main(["fit-actuators", str(valve_dir / "run.mcap"), "--out", str(out), "--holdout-fraction", "0",
               "--models", "linear,asymmetric", "--no-figures"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    summary = json.loads(cap.out)
    assert summary["chosen_model"] == ["linear"]
    assert summary["candidates"][0]["asymmetric"]["held_out_fit_percent"] is None
    a = tomllib.loads((out / "actuators.toml").read_text(encoding="utf-8"))["actuator"]["0"]
    assert "held_out_fit_percent" not in a and "held_out_fit_percent" not in a["models"]["asymmetric"]
    # in-sample the asymmetric model still fits the fill/vent chamber better than the linear one
    assert a["models"]["asymmetric"]["in_sample_fit_percent"] > a["models"]["linear"]["in_sample_fit_percent"]
