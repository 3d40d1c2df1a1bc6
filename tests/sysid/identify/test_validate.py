"""Validation metrics against closed forms, simulated truth, and the figures (Agg) of sysid.identify.plots."""

from __future__ import annotations

import numpy as np
import pytest

from sysid.errors import OutputExistsError, ParameterError, ShapeError
from sysid.identify.experiment import Experiment
from sysid.identify.plots import plot_cost_landscape, plot_intervals, plot_measured_vs_predicted, save_figure
from sysid.identify.results import FitResult, Interval, LandscapeSummary
from sysid.identify.validation import autocorrelation, fit_percent, vaf_percent, validate, whiteness
from sysid.model.params import arm_001
from sysid.simulate.integrator import simulate, step_commands


def test_fit_and_vaf_closed_forms():
    t = np.linspace(0, 1, 1000)
    y = np.stack([np.sin(2 * np.pi * t), 2 + np.cos(6 * t)], axis=1)
    np.testing.assert_allclose(fit_percent(y, y), 100.0)
    np.testing.assert_allclose(fit_percent(y, np.broadcast_to(y.mean(axis=0), y.shape)), 0.0, atol=1e-12)
    # y_hat = y + 0.1 (y - mean): ||y - y_hat|| = 0.1 ||y - mean|| -> fit 90 %, VAF 99 %
    yh = y + 0.1 * (y - y.mean(axis=0))
    np.testing.assert_allclose(fit_percent(y, yh), 90.0)
    np.testing.assert_allclose(vaf_percent(y, yh), 99.0)
    # a constant offset costs fit but not VAF (VAF ignores the mean of the error)
    assert np.all(vaf_percent(y, y + 0.3) == pytest.approx(100.0))


def test_autocorrelation_of_ar1():
    rng = np.random.default_rng(0)
    n, phi = 20000, 0.6
    e = np.zeros(n)
    w = rng.normal(size=n)
    for i in range(1, n):
        e[i] = phi * e[i - 1] + w[i]
    r = autocorrelation(e, 5)[:, 0]
    # r(k) = phi^k for AR(1); sampling sd ~ 1/sqrt(n) * small factor ~ 0.01
    np.testing.assert_allclose(r, phi ** np.arange(1, 6), atol=0.03)
    assert whiteness([e[:2000, None]], max_lag=10)["white"] == [False]


def test_whiteness_of_white_noise():
    rng = np.random.default_rng(1)
    res = [rng.normal(size=(800, 3)), rng.normal(size=(500, 3))]
    w = whiteness(res, max_lag=20)
    assert all(w["white"])
    # about 5 % of lags beyond +-1.96/sqrt(N) for white noise; 3 x 40 lags: well below 15 %
    assert max(w["fraction_outside"]) < 0.15
    assert w["dof"] == 40


def _steps(truth, amps, noise, seed):
    rng = np.random.default_rng(seed)
    out, cmds = [], []
    for amp in amps:
        t_u, u = step_commands(amp, t_step=0.3, duration=2.0, rate_hz=66.7)
        t = np.arange(0.0, 2.0 + 1e-9, 0.01)
        r = simulate(truth, t_u, u, t_out=t, rtol=1e-9, atol=1e-11)
        out.append(Experiment(t=t, u=u[np.searchsorted(t_u, t, side="right") - 1],
                              q=r.q + rng.normal(scale=noise, size=r.q.shape), name=f"s{amp:.0f}"))
        cmds.append((t_u, u))
    return out, cmds


def test_validate_truth_on_noise_free_data_is_perfect():
    truth = arm_001()
    exps, cmds = _steps(truth, (400.0, 800.0), 0.0, 0)
    rep = validate(truth, exps, commands=cmds)
    # the same simulator at tolerances 1e-7 (validation) vs 1e-9 (data): agreement ~1e-6 rad
    assert np.all(rep.rmse < 1e-5)
    assert np.all(rep.fit_percent > 99.99)
    assert rep.n_samples == 2 * 201
    d = rep.to_dict()
    assert len(d["per_experiment"]) == 2 and "predictions" not in d


def test_validate_noise_level_and_wrong_model():
    truth = arm_001()
    exps, cmds = _steps(truth, (400.0, 800.0), 0.004, 1)
    rep = validate(truth, exps, commands=cmds)
    # RMSE of 402 samples of N(0, 0.004^2) per segment: relative sd ~ 1/sqrt(2 * 402) = 3.5 %
    np.testing.assert_allclose(rep.rmse, 0.004, rtol=0.12)
    assert all(rep.whiteness["white"])
    wrong = validate(truth.replace(stiffness=0.8), exps, commands=cmds)
    assert np.all(wrong.fit_percent < rep.fit_percent)
    assert not all(wrong.whiteness["white"])  # a 40 % stiffness error leaves structured residuals


def test_validate_rejects_mismatched_experiment():
    truth = arm_001()
    t = np.linspace(0, 1, 50)
    with pytest.raises(ShapeError, match="segments"):
        validate(truth, [Experiment(t=t, u=np.zeros((50, 2)), q=np.zeros((50, 2)))])
    with pytest.raises(ParameterError, match="initial_state"):
        validate(truth, [Experiment(t=t, u=np.zeros((50, 5)), q=np.zeros((50, 5)))], initial_state="x")


# --------------------------------------------------------------------------- figures
def _result() -> FitResult:
    p = arm_001()
    iv = {"stiffness_Nm_per_rad": Interval(p.stiffness, p.stiffness * 0.9, p.stiffness * 1.1, np.full(5, 0.05)),
          "gamma_s": Interval(p.actuation.gamma, p.actuation.gamma - 0.01, p.actuation.gamma + 0.01,
                              np.full(5, 0.005), log_scale=False)}
    land = LandscapeSummary(np.linspace(0.05, 0.3, 6), np.array([0.0]), np.random.default_rng(0).random((5, 6)) + 1,
                            p.actuation.gamma, np.zeros(5), 1.0, 6**5)
    return FitResult(params=p, intervals=iv, landscape=land, diagnostics={"scale_weakly_identified": True},
                     settings={"share_stiffness": True, "share_gamma": False})


def test_figures_and_save(tmp_path):
    truth = arm_001()
    exps, cmds = _steps(truth, (500.0,), 0.003, 2)
    rep = validate(truth, exps, commands=cmds)
    fig = plot_measured_vs_predicted(exps, rep.predictions)
    assert len(fig.axes) == 5  # one panel per segment
    res = _result()
    cost = np.random.default_rng(1).random((1, 6, 6, 6, 6, 6)) + 1
    axes = ["dead_time"] + [f"gamma[{j}]" for j in range(5)]
    fig2 = plot_cost_landscape(res.landscape, cost=cost, axes_names=axes, pair=(0, 1))
    assert len(fig2.axes) == 3  # marginals, 2-D slice, colour bar
    fig3 = plot_intervals(res, truth={"stiffness_Nm_per_rad": truth.stiffness})
    # shared stiffness drawn once, five gammas
    assert len(fig3.axes[0].get_yticks()) == 6
    out = save_figure(fig, tmp_path / "fit.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(OutputExistsError, match="--force"):
        save_figure(fig2, tmp_path / "fit.png")
    save_figure(fig2, tmp_path / "fit.png", force=True)
    assert save_figure(fig3, tmp_path / "iv.svg").read_text().lstrip().startswith("<?xml")
    with pytest.raises(ShapeError):
        plot_measured_vs_predicted(exps, [np.zeros((3, 5))])
