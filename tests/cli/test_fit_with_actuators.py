"""``softarm fit --actuators FILE``: time constants and dead times held from ``softarm fit-actuators``.

A two-segment arm whose actuators are known (gain, gamma, dead time) is recorded twice, the way a
lab does it: a pressure log (commands and each chamber's pressure, no mocap) for
``softarm fit-actuators``, and step responses (mocap frames and commands, no pressures) for
``softarm fit``.  The steps alone cannot give gamma here (the grid offers 0.04, 0.22 and 0.4 s and
the refinement would move it); the arm fit must hold the file's values.
"""

from __future__ import annotations

import hashlib
import json
import tomllib

import numpy as np
import pytest

from cli.main import main
from sensing.io.manifest import ActuatorOutputRole, ArmGeometry, CommandRole, FrameRole, Manifest, Units
from sysid.identify.results import read_params_toml
from sysid.model.params import Actuation, ArmParams
from sysid.simulate.integrator import simulate, step_commands

GAMMA = np.array([0.08, 0.16])  # [s] the actuators' time constants
DEAD = 0.03  # [s] the pneumatic line's dead time, the same for both chambers
TRUTH = ArmParams(n_segments=2, lengths=0.063, masses=0.034, stiffness=0.56, damping=0.1066,
                  actuation=Actuation(kind="segment_torque", gain=1e-3 * np.array([0.2, 0.24]), gamma=GAMMA,
                                      dead_time=[DEAD, DEAD], command_unit="tick"),
                  gravity=None, name="two-segment test arm")
KPA_PER_TICK = 0.055  # chamber pressure per command tick
NOISE_KPA = 0.05


def closed_step(t: np.ndarray, gamma: float) -> np.ndarray:
    """1/(gamma s + 1)^2 unit step response, written out independently of the code under test."""
    return np.where(t >= 0, 1.0 - (1.0 + t / gamma) * np.exp(-np.maximum(t, 0.0) / gamma), 0.0)


def pressure_log(seed: int = 3, duration: float = 10.0):
    """Random steps (50 Hz) on both chambers; pressures at 100 Hz: superposed closed-form steps."""
    from sensing.io.recording import Channel, Recording

    rng = np.random.default_rng(seed)
    t_u = np.arange(0.0, duration, 0.02)
    u = np.zeros((t_u.size, 2))
    for j in range(2):
        edges = np.cumsum(rng.uniform(0.3, 1.0, 40))
        lev = np.concatenate([[0.0], rng.uniform(0.0, 900.0, edges.size)])
        u[:, j] = lev[np.searchsorted(edges, t_u, side="right")]
    t = np.arange(0.0, duration, 0.01)
    y = np.empty((t.size, 2))
    for j in range(2):
        k = np.flatnonzero(np.diff(u[:, j])) + 1
        y[:, j] = 101.3 + KPA_PER_TICK * sum((u[i, j] - u[i - 1, j]) * closed_step(t - t_u[i] - DEAD, GAMMA[j])
                                             for i in k)
    y += rng.normal(scale=NOISE_KPA, size=y.shape)
    ns = lambda s: np.round(s * 1e9).astype(np.int64)  # noqa: E731
    return Recording({
        "/commands": Channel(ns(t_u), u, unit="tick", source="/commands", fields=("c0", "c1"), kind="command"),
        "/pressure": Channel(ns(t), y, unit="kPa", source="/pressure", fields=("p0", "p1")),
    })


def step_log(amp: float, seed: int, truth: ArmParams = TRUTH):
    """A 4-s step of ``amp`` ticks on both actuators, as TF frames (100 Hz, 0.3 mm / 0.3 deg noise)."""
    from sensing.mocap.synthetic import mocap_recording

    t_u, u = step_commands(amp, t_step=0.5, duration=4.0, rate_hz=66.7, m=2)
    sim = simulate(truth, t_u, u, 4.0, output_rate_hz=1000.0, rtol=1e-8, atol=1e-10)
    return mocap_recording(sim.t, sim.frames(), t_u, u, mocap_rate_hz=100.0, command_rate_hz=None,
                           pos_noise_m=3e-4, rot_noise_deg=0.3, drop_fraction=0.01, seed=seed, command_unit="tick")


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    from sensing.io.mcap_io import write_mcap

    d = tmp_path_factory.mktemp("act_logs")
    (d / "pressure").mkdir()
    (d / "pressure" / "manifest.toml").write_text(Manifest(
        commands=tuple(CommandRole(index=j, channel="/commands", field=f"c{j}", unit="tick") for j in range(2)),
        actuator_outputs=tuple(ActuatorOutputRole(index=j, channel="/pressure", field=f"p{j}", quantity="pressure",
                                                  unit="kPa") for j in range(2)),
    ).to_toml(), encoding="utf-8")
    pressure = write_mcap(pressure_log(), d / "pressure" / "run.mcap")
    (d / "steps").mkdir()
    man = d / "steps" / "manifest.toml"
    man.write_text(Manifest(
        commands=tuple(CommandRole(index=j, channel="/commands", field=j, unit="tick") for j in range(2)),
        frames=tuple(FrameRole(index=j, channel="/tf/base" if j == 0 else f"/tf/end{j}") for j in range(3)),
        units=Units(position="m", up_axis="z"), arm=ArmGeometry(n_segments=2, lengths_m=(0.063, 0.063)),
    ).to_toml(), encoding="utf-8")
    steps = [write_mcap(step_log(a, 40 + k), d / "steps" / f"step_{a:.0f}.mcap") for k, a in enumerate((300.0, 900.0))]
    return pressure, steps, man


QUICK = ["--mass-kg", "0.034", "--gamma-grid", "0.04:0.4:3", "--n-refine", "1", "--max-nfev", "5",
         "--no-swap-check", "--no-figures"]


def test_fit_holds_gamma_and_dead_time_from_fit_actuators(logs, tmp_path, capsys):
    pressure, steps, _ = logs
    act = tmp_path / "act"
    assert main(["fit-actuators", str(pressure), "--out", str(act), "--no-figures"]) == 0
    capsys.readouterr()
    toml_path = act / "actuators.toml"
    doc = tomllib.loads(toml_path.read_text(encoding="utf-8"))["actuator"]
    g_file = np.array([doc[str(j)]["gamma_s"] for j in range(2)])
    tau_file = np.array([doc[str(j)]["dead_time_s"] for j in range(2)])
    # the file holds the actuator truth: 50 Pa of noise on ~10-50 kPa steps, 1000 samples per
    # chamber (measured: gamma within 0.03 %, dead times within 0.05 ms, standard errors 0.08 and
    # 0.14 ms); 1 % and 1 ms are over 10 standard errors
    np.testing.assert_allclose(g_file, GAMMA, rtol=0.01)
    np.testing.assert_allclose(tau_file, DEAD, atol=1e-3)

    out = tmp_path / "fit"
    code = main(["fit", *map(str, steps), "--actuators", str(toml_path), *QUICK, "--out", str(out)])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    summary = json.loads(cap.out)
    assert summary["gamma_from_file"] == str(toml_path) and not summary["gamma_from_actuator_outputs"]
    params, extra = read_params_toml(out / "params.toml")
    # held, not refitted: the same numbers through two TOML files (floats written with round-trip
    # precision), where the grid's nearest value is 0.04 or 0.22 s and 5 refinement steps would move it
    np.testing.assert_allclose(params.actuation.gamma, g_file, rtol=1e-12)
    # each chamber's dead time held as the file gives it (here they agree to 0.06 ms), with its std
    np.testing.assert_allclose(params.actuation.dead_time, tau_file, rtol=1e-12)
    assert np.ravel(extra["settings"]["dead_time_grid"]) == pytest.approx(tau_file, rel=1e-12)
    assert extra["intervals"]["dead_time_s"].method.startswith("held (given std)")
    src = extra["settings"]["actuators_from"]
    assert src["file"] == str(toml_path)
    assert src["sha256"] == hashlib.sha256(toml_path.read_bytes()).hexdigest()
    assert extra["settings"]["actuator_fit"]["source"] == "actuators file"
    iv = extra["intervals"]["gamma_s"]  # the held values keep the file's standard errors
    assert iv.method.startswith("held (given std)")  # (a mismatch note may follow)
    g_std = np.array([doc[str(j)]["gamma_std_s"] for j in range(2)])
    np.testing.assert_allclose(iv.std, g_std, rtol=1e-12)
    np.testing.assert_allclose((iv.high - iv.low) / 2, 1.96 * g_std, rtol=1e-4)  # 95 %: z = 1.95996
    assert "time constants held at actuators file" in cap.err
    # with gamma and the dead time right, the steps give the arm's sharp ratio alpha/k (measured:
    # within 0.07 % after 5 refinement steps, 0.3 mm / 0.3 deg mocap noise); 2 % (the acceptance
    # tests allow 3 % for a full fit) leaves ~30x that for other BLAS and libm
    np.testing.assert_allclose(params.actuation.gain / params.stiffness, TRUTH.actuation.gain / TRUTH.stiffness,
                               rtol=0.02)


def test_fit_refuses_a_wrong_actuators_file(logs, tmp_path, capsys):
    pressure, steps, man = logs
    act = tmp_path / "act"
    assert main(["fit-actuators", str(pressure), "--out", str(act), "--no-figures"]) == 0
    capsys.readouterr()
    three = tmp_path / "three.toml"  # a third actuator the arm does not have
    three.write_text((act / "actuators.toml").read_text(encoding="utf-8")
                     + "\n[actuator.2]\ngain = 0.05\ngamma_s = 0.1\ndead_time_s = 0.0\n", encoding="utf-8")
    assert main(["fit", *map(str, steps), "--actuators", str(three), *QUICK, "--out", str(tmp_path / "f1")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error:") and "3 actuator(s), the arm has 2" in err[-1], err
    assert not (tmp_path / "f1").exists()
    # a TOML that is no actuators file (the steps' manifest): refused before any recording is read
    assert main(["fit", *map(str, steps), "--actuators", str(man), *QUICK, "--out", str(tmp_path / "f2")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not an actuators file" in err[0], err
    assert not (tmp_path / "f2").exists()


def test_fit_holds_each_actuators_own_dead_time(logs, tmp_path, capsys):
    """Chambers on lines of different length (10 and 60 ms): each dead time is held as the file gives it."""
    from sensing.io.mcap_io import write_mcap

    _, _, man = logs
    dead = np.array([0.01, 0.06])  # [s]
    truth = TRUTH.replace(actuation_dead_time=dead)
    d = tmp_path / "steps"
    d.mkdir()
    (d / "manifest.toml").write_text(man.read_text(encoding="utf-8"), encoding="utf-8")
    steps = [write_mcap(step_log(a, 60 + k, truth), d / f"step_{a:.0f}.mcap") for k, a in enumerate((300.0, 900.0))]
    act = tmp_path / "actuators.toml"  # what softarm fit-actuators writes for these chambers
    act.write_text("".join(
        f"[actuator.{j}]\ngain = {KPA_PER_TICK}\ngamma_s = {GAMMA[j]}\ndead_time_s = {dead[j]}\noffset = 101.3\n"
        f"gain_std = 1e-5\ngamma_std_s = 1e-4\ndead_time_std_s = {1e-4 * (j + 1)}\n\n" for j in range(2)),
        encoding="utf-8")
    out = tmp_path / "fit"
    code = main(["fit", *map(str, steps), "--actuators", str(act), *QUICK, "--dead-time-grid", "0:0.1:3",
                 "--out", str(out)])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    params, extra = read_params_toml(out / "params.toml")
    np.testing.assert_allclose(params.actuation.dead_time, dead, rtol=1e-12)  # held, each its own
    assert "dead_time_grid ([0.0, 0.05, 0.1] s) is not searched" in cap.err  # the grid given is not used
    iv = extra["intervals"]["dead_time_s"]
    assert iv.method.startswith("held (given std)")
    np.testing.assert_allclose(iv.std, [1e-4, 2e-4], rtol=1e-12)
    assert "each actuator's dead time too: [0.01, 0.06] s" in cap.err and "dead times differ" not in cap.err
    summary = (out / "report" / "summary.md").read_text(encoding="utf-8")
    assert "| dead time [s][1] | 0.01 |" in summary and "| dead time [s][2] | 0.06 |" in summary
    # with gamma and both dead times right, 5 refinement steps give alpha/k within 0.1 % and k/d
    # within 1.6 % (measured; 0.3 mm / 0.3 deg mocap noise); holding their mean, 35 ms, instead puts
    # k/d at +160 % and alpha/k 30 % off (measured).  3 % on k/d as the identification tests allow
    ratio = params.actuation.gain / params.stiffness
    np.testing.assert_allclose(ratio, TRUTH.actuation.gain / TRUTH.stiffness, rtol=0.02)
    assert params.stiffness[0] / params.damping[0] == pytest.approx(0.56 / 0.1066, rel=0.03)
