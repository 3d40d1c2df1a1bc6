"""Nonlinear actuator candidates: the exact simulation, recovery of known valves and servos, and the choice.

Synthetic records are generated independently of the code under test: by integrating each
actuator's ODE with fixed-step Runge-Kutta, or from closed-form step and ramp responses.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from sysid.errors import ParameterError
from sysid.identify.actuator import filter_commands
from sysid.identify.actuator_models import (
    MODEL_KINDS,
    ActuatorModel,
    fit_actuator_models,
    parse_model_kinds,
    predict_actuator,
    simulate_actuator,
)


def random_steps(rng: np.random.Generator, duration: float, lo: float, hi: float, dt: float = 0.02,
                 hold: tuple[float, float] = (0.4, 1.5), start: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Commands at ``1/dt`` Hz holding random levels in ``[lo, hi]`` for 0.4-1.5 s each."""
    t_u = np.arange(0.0, duration, dt)
    edges = np.cumsum(rng.uniform(*hold, int(duration / hold[0]) + 2))
    lev = np.concatenate([[start], rng.uniform(lo, hi, edges.size)])
    return t_u, lev[np.searchsorted(edges, t_u, side="right")]


def ode_response(t: np.ndarray, t_u: np.ndarray, u: np.ndarray, *, g_up: float, g_dn: float, dead: float,
                 rate: float = np.inf, v_pre: float | None = None, dt: float = 1e-3) -> np.ndarray:
    """Second-stage state of: slew (rate) -> tau x1' = r - x1, tau x2' = x1 - x2, tau by the sign of r - x1.

    Integrated with classical Runge-Kutta in 1-ms steps (error ~ (dt/tau)^4 ~ 1e-7 of a step for
    tau >= 0.05 s); the slewed reference moves by at most ``rate dt`` a step (exact on ramps that
    start on the step grid: commands on a 20-ms clock, dead times in whole ms), read at each
    stage's time by linear interpolation.  Outputs are read at the nearest step (``t`` on the grid).
    """
    n = int(round(t[-1] / dt)) + 1
    grid = np.arange(n) * dt
    k = np.searchsorted(t_u + dead, grid + 1e-9, side="right") - 1
    v0 = u[0] if v_pre is None else v_pre
    target = np.where(k >= 0, u[np.maximum(k, 0)], v0)
    r = np.empty(n)
    r[0] = v0
    step = rate * dt
    for i in range(1, n):  # the command held at the step's start drives the step
        r[i] = r[i - 1] + min(max(target[i - 1] - r[i - 1], -step), step)
    x1 = x2 = float(v0)
    out = np.empty(n)
    out[0] = x2
    for i in range(1, n):
        ra, rb = r[i - 1], r[i]
        rm = 0.5 * (ra + rb)
        tau = g_up if (rb > ra or (rb == ra and target[i - 1] > x1)) else g_dn

        def f(a1: float, a2: float, ref: float, tau: float = tau) -> tuple[float, float]:
            return (ref - a1) / tau, (a1 - a2) / tau

        k1 = f(x1, x2, ra)
        k2 = f(x1 + 0.5 * dt * k1[0], x2 + 0.5 * dt * k1[1], rm)
        k3 = f(x1 + 0.5 * dt * k2[0], x2 + 0.5 * dt * k2[1], rm)
        k4 = f(x1 + dt * k3[0], x2 + dt * k3[1], rb)
        x1 += dt / 6.0 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        x2 += dt / 6.0 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        out[i] = x2
    return out[np.round(t / dt).astype(int)]


def closed_step(t: np.ndarray, gamma: float) -> np.ndarray:
    """1/(gamma s + 1)^2 unit step response."""
    return np.where(t >= 0, 1.0 - (1.0 + t / gamma) * np.exp(-np.maximum(t, 0.0) / gamma), 0.0)


# --------------------------------------------------------------------------- the simulation
def test_simulation_without_nonlinearity_equals_the_linear_filter():
    rng = np.random.default_rng(1)
    t_u, u = random_steps(rng, 20.0, -500, 500)
    t = np.arange(0.0, 20.0, 0.01)
    x = simulate_actuator(t, t_u, u, gamma_rise=0.13, dead_time=0.377)
    ref = filter_commands(t, t_u, u[:, None], 0.13, 0.377)[:, 0]
    # both exact (closed forms between command changes): agreement to rounding of ~1e3-unit commands
    np.testing.assert_allclose(x, ref, atol=1e-8 * 500)


def test_rise_and_fall_time_constants_follow_closed_form_steps():
    """Up from rest with gamma_rise, then (after settling) down with gamma_fall: two closed-form steps."""
    t_u = np.array([0.0, 1.0, 6.0])
    u = np.array([0.0, 10.0, 4.0])
    t = np.linspace(0.0, 12.0, 1201)
    x = simulate_actuator(t, t_u, u, gamma_rise=0.1, gamma_fall=0.4, dead_time=0.2)
    up = t < 6.2
    # after 5 s = 50 rise constants the up-step has settled to 1e-20: the down-step starts from rest
    np.testing.assert_allclose(x[up], 10.0 * closed_step(t[up] - 1.2, 0.1), atol=1e-9)
    np.testing.assert_allclose(x[~up], 10.0 - 6.0 * closed_step(t[~up] - 6.2, 0.4), atol=1e-9)


def test_rate_limit_is_a_ramp_and_matches_the_ode():
    t_u = np.array([0.0, 0.5, 3.0])
    u = np.array([0.0, 800.0, 200.0])
    t = np.linspace(0.0, 6.0, 601)
    # no filter: the slewed command itself, a ramp at 400 units/s from 0.5 s (and the dead time 0.1 s)
    x0 = simulate_actuator(t, t_u, u, gamma_rise=0.0, dead_time=0.1, rate=400.0)
    ramp = np.where(t < 3.1, np.clip((t - 0.6) * 400.0, 0.0, 800.0), np.clip(800.0 - (t - 3.1) * 400.0, 200.0, 800.0))
    np.testing.assert_allclose(x0, ramp, atol=1e-9)
    # with the double pole and rise/fall constants: the independent ODE integration
    x = simulate_actuator(t, t_u, u, gamma_rise=0.08, gamma_fall=0.2, dead_time=0.1, rate=400.0)
    ref = ode_response(t, t_u, u, g_up=0.08, g_dn=0.2, dead=0.1, rate=400.0)
    # Runge-Kutta in 1-ms steps: ~(dt/tau)^4 of the 800-unit travel, plus the ramp corners between
    # steps (second order in dt): agreement to 0.01 units of 800
    np.testing.assert_allclose(x, ref, atol=0.01)


# --------------------------------------------------------------------------- recovery from records
def _record(seed: int, duration: float, model: dict, *, lo: float = 0.0, hi: float = 900.0, noise: float = 0.05,
            static=None):
    rng = np.random.default_rng(seed)
    t_u, u = random_steps(rng, duration, lo, hi)
    t = np.arange(0.0, duration, 0.01)
    v = u if static is None else static(u)
    x = ode_response(t, t_u, v, **model)
    return t, x, t_u, u, rng


def test_asymmetric_valve_fill_and_vent_constants_recovered():
    """A valve filling with 0.06 s and venting with 0.25 s; the asymmetric candidate finds both and wins held-out."""
    t, x, t_u, u, rng = _record(3, 40.0, {"g_up": 0.06, "g_dn": 0.25, "dead": 0.08})
    y = 101.3 + 0.05 * x + rng.normal(scale=0.05, size=t.size)  # kPa: 45 kPa swings, 50 Pa noise
    res = fit_actuator_models([(t, y, t_u, u)], splits=[28.0])
    c = res.candidates[0]
    m = c["asymmetric"].model
    # 50 Pa noise on 45-kPa swings over 2,800 samples: time constants to a few per cent (seeded record)
    assert m.gamma_rise == pytest.approx(0.06, rel=0.05)
    assert m.gamma_fall == pytest.approx(0.25, rel=0.05)
    assert m.dead_time == pytest.approx(0.08, abs=0.005)
    assert m.gain == pytest.approx(0.05, rel=0.01)
    # the linear model averages the two constants and misses both edges; the true-class model is
    # left with the noise only (fit ~99.7 %)
    assert c["asymmetric"].held_out_fit_percent > 99.0
    assert c["asymmetric"].held_out_fit_percent > c["linear"].held_out_fit_percent + 2.0
    assert res.chosen[0] == "asymmetric"
    assert set(c) == set(MODEL_KINDS)  # every candidate reported


def test_saturating_actuator_rate_and_range_recovered():
    """A servo slewing at 500 units/s with travel clipped at 700 units: the saturating candidate finds both."""
    t, x, t_u, u, rng = _record(4, 40.0, {"g_up": 0.05, "g_dn": 0.05, "dead": 0.1, "rate": 500.0},
                                static=lambda c: np.minimum(c, 700.0))
    y = 0.98 * x + 3.0 + rng.normal(scale=1.0, size=t.size)  # 1-unit noise
    res = fit_actuator_models([(t, y, t_u, u)], splits=[28.0], models="linear,saturating")
    c = res.candidates[0]
    m = c["saturating"].model
    assert set(c) == {"linear", "saturating"}
    # ramps of up to 1.8 s over 60 steps pin the rate; the clipped levels (~20 % of them) the range:
    # to 2 % (the 1-unit noise on hundreds of units of travel)
    assert m.rate == pytest.approx(500.0, rel=0.02)
    assert m.upper == pytest.approx(700.0, rel=0.02)
    assert m.gamma_rise == pytest.approx(0.05, rel=0.15)  # the slew hides most of the short filter
    assert c["saturating"].held_out_fit_percent > c["linear"].held_out_fit_percent + 2.0
    assert res.chosen[0] == "saturating"


def test_hammerstein_map_recovered():
    """A valve whose pressure gain falls with the command: f(u) = 60 (1 - exp(-u / 400)) kPa."""
    def f(c):
        return 60.0 * (1.0 - np.exp(-np.asarray(c) / 400.0))

    t, x, t_u, u, rng = _record(5, 40.0, {"g_up": 0.1, "g_dn": 0.1, "dead": 0.05}, static=f)
    y = 101.3 + x + rng.normal(scale=0.05, size=t.size)
    res = fit_actuator_models([(t, y, t_u, u)], splits=[28.0], models=["linear", "hammerstein"], segments=6)
    c = res.candidates[0]
    m = c["hammerstein"].model
    levels = np.unique(u)
    fitted = m.map_command(levels) + m.offset
    # straight pieces through a curve: the interpolant through the knots deviates by at most
    # h^2 max|f''| / 8 on each piece (f'' = -60/400^2 exp(-u/400)); the least-squares pieces stay
    # within that bound, plus 0.1 kPa for the 50-Pa noise
    h = np.diff(m.knots)
    bound = float(np.max(h**2 * 60.0 / 400.0**2 * np.exp(-m.knots[:-1] / 400.0) / 8.0))
    assert bound < 1.5  # six pieces over 0-900 units
    np.testing.assert_allclose(fitted, 101.3 + f(levels), atol=bound + 0.1)
    assert np.all(np.diff(m.values) >= 0)  # monotone
    assert m.gamma_rise == pytest.approx(0.1, rel=0.05)
    assert c["hammerstein"].held_out_fit_percent > c["linear"].held_out_fit_percent + 1.0
    assert res.chosen[0] == "hammerstein"


def test_multi_turn_servo_offset_carried_to_another_run():
    """Two runs of a servo whose error grows with the twist from rest; the second reads one turn (4096) higher.

    Fitted on run A, scored on all of run B: a shared offset applies the gain to absolute ticks
    (a 0.015 x 4096 = 61-tick bias); increments from each run's first output carry over.
    """
    runs = []
    for seed, rest in ((6, 250.0), (7, 250.0 + 4096.0)):
        rng = np.random.default_rng(seed)
        t_u, u = random_steps(rng, 30.0, rest - 900, rest + 900, start=rest)
        t = np.arange(0.0, 30.0, 0.05)
        x = ode_response(t, t_u, u, g_up=0.07, g_dn=0.07, dead=0.3)
        y = rest + 0.985 * (x - rest) + np.round(rng.normal(scale=0.5, size=t.size))  # 1-tick quantised
        runs.append((t, y, t_u, u))
    shared = fit_actuator_models(runs, splits=[np.inf, -np.inf], models="linear")
    inc = fit_actuator_models(runs, splits=[np.inf, -np.inf], models="linear", increments=True)
    lin_s, lin_i = shared.candidates[0]["linear"], inc.candidates[0]["linear"]
    assert lin_i.model.gain == pytest.approx(0.985, abs=0.002)  # 1-tick noise on 1,800-tick swings
    # held-out on run B: the increments model is left with the 1-tick quantisation (~99.9 %); the
    # shared offset misses by ~61 ticks on ~500-tick swings
    assert lin_i.held_out_fit_percent > 99.0
    assert lin_s.held_out_fit_percent < lin_i.held_out_fit_percent - 5.0
    assert lin_i.held_out_rmse < 2.0 < 20.0 < lin_s.held_out_rmse
    # the fit carried by hand: the model run on B from B's first output reproduces the scored prediction
    t, y, t_u, u = runs[1]
    y_hat = predict_actuator(lin_i.model, t, t_u, u, y_first=y[0])
    assert np.sqrt(np.mean((y - y_hat) ** 2)) == pytest.approx(lin_i.held_out_rmse, rel=1e-9)


def test_linear_truth_keeps_the_linear_model_and_reports_every_candidate():
    t, x, t_u, u, rng = _record(8, 30.0, {"g_up": 0.1, "g_dn": 0.1, "dead": 0.2})
    y = 2.0 * x + rng.normal(scale=0.5, size=t.size)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = fit_actuator_models([(t, y, t_u, u)], splits=[21.0])
    c = res.candidates[0]
    assert list(c) == list(MODEL_KINDS)
    for cand in c.values():
        # each nests the linear model: none falls below it in-sample by more than a refinement tolerance
        assert cand.in_sample_fit_percent >= c["linear"].in_sample_fit_percent - 0.05
        assert np.isfinite(cand.held_out_fit_percent) and cand.seconds >= 0
    # no candidate beats the true-class linear model by the 0.5-point margin held-out
    assert res.chosen[0] == "linear"
    # round trip of every model's parameters
    for cand in c.values():
        back = ActuatorModel.from_dict(cand.model.to_dict())
        np.testing.assert_allclose(predict_actuator(back, t, t_u, u), predict_actuator(cand.model, t, t_u, u),
                                   rtol=1e-12, atol=1e-9)


def test_model_kinds_and_bad_input_refused():
    assert parse_model_kinds("all") == MODEL_KINDS
    assert parse_model_kinds("hammerstein") == ("linear", "hammerstein")
    with pytest.raises(ParameterError, match="expected a comma-separated list"):
        parse_model_kinds("linear,spline")
    t = np.arange(0.0, 5.0, 0.01)
    t_u, u = random_steps(np.random.default_rng(9), 5.0, 0, 1)
    with pytest.raises(ParameterError, match="initial"):
        fit_actuator_models([(t, np.zeros(t.size), t_u, u)], initial="rest")
    with pytest.raises(ParameterError, match="one per record"):
        fit_actuator_models([(t, np.zeros(t.size), t_u, u)], splits=[1.0, 2.0])
    m = ActuatorModel("linear", 1.0, 0.1, 0.1, 0.0, 0.0, increments=True)
    with pytest.raises(ParameterError, match="y_first"):
        predict_actuator(m, t, t_u, u)


# --------------------------------------------------------------------------- real servos
def test_real_servos_slew_and_multi_turn_offset_held_out(realdata):
    """Dynamixel goal -> position of a real HSA robot, fitted on one run and scored on all of another.

    Run 20221011_174514 (staircase to 2,000 ticks and back in one 2,048-tick move) is fitted;
    20221012_101903 (another day; motor 2 reads one turn higher) is held out whole.  Motors 0
    and 2 (the multi-turn one).
    """
    from sensing.io.hsa import read_hsa

    runs = []
    for name in ("20221011_174514", "20221012_101903"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the reader's note on the zero first row
            rec = read_hsa(realdata / "hsa-kinematic-model-tudelft" / "experiments" / name)
        g, p = rec["servo/goal_position"], rec["servo/present_position"]
        t = (g.t_ns - g.t_ns[0]) * 1e-9
        runs.append((t, p.values[:, [0, 2]], t, g.values[:, [0, 2]]))
    kw = {"splits": [np.inf, -np.inf], "models": "linear,saturating", "gamma_grid": np.linspace(0.0, 0.3, 16),
          "dead_time_grid": np.arange(0.0, 0.8, 0.04)}
    shared = fit_actuator_models(runs, **kw)
    inc = fit_actuator_models(runs, increments=True, initial="output", **kw)
    for j in range(2):
        c = inc.candidates[j]
        # the servo slews at a profile velocity (measured ~320 ticks/s): the rate-limited model follows the
        # 2,048-tick moves the linear one smears (measured held-out 98.1-98.3 % against 93.4-93.5 %)
        assert c["saturating"].held_out_fit_percent > c["linear"].held_out_fit_percent + 3.0
        assert 250.0 < c["saturating"].model.rate < 400.0
        assert inc.chosen[j] == "saturating"
    # the multi-turn motor: a shared offset applies the gain to absolute ticks a turn away (measured
    # 88.7 % held-out); increments carry over (measured 98.1 %)
    assert inc.candidates[1]["saturating"].held_out_fit_percent > \
        shared.candidates[1]["saturating"].held_out_fit_percent + 5.0
