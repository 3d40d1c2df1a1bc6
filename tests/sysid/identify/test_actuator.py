"""Actuator filter, actuator identification and step metrics against closed forms and ODE solutions."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm
from scipy.optimize import brentq

from sysid.errors import DataError, NotIdentifiableError, ShapeError
from sysid.identify.actuator import (
    double_pole_step,
    filter_bank,
    filter_commands,
    fit_actuator_records,
    fit_actuators,
    step_metrics,
    step_metrics_table,
)


def closed_step(t: np.ndarray, gamma: float) -> np.ndarray:
    """1/(gamma s + 1)^2 unit step response written out independently."""
    t = np.asarray(t, float)
    return np.where(t >= 0, 1.0 - (1.0 + t / gamma) * np.exp(-np.maximum(t, 0) / gamma), 0.0)


def expm_reference(t: np.ndarray, t_u: np.ndarray, u: np.ndarray, gamma: float, delay: float) -> np.ndarray:
    """Piecewise propagation with scipy.linalg.expm of the augmented (states + held input) matrix."""
    a = np.array([[-1 / gamma, 0, 1 / gamma], [1 / gamma, -1 / gamma, 0], [0, 0, 0]])
    events = sorted(set((t_u + delay).tolist()) | set(t.tolist()))
    state = np.array([u[0], u[0], u[0]])
    out = {}
    now = events[0] if events[0] < t[0] else t[0]
    for ev in events:
        if ev > now:
            state = expm(a * (ev - now)) @ state
            now = ev
        k = np.searchsorted(t_u + delay, ev, side="right") - 1
        if k >= 0:
            state[2] = u[k]
        out[ev] = state[1]
    return np.array([out[x] for x in t])


def test_step_matches_closed_form_with_dead_time():
    t = np.linspace(0.0, 2.0, 401)
    t_u = np.array([0.0, 0.3037])
    u = np.array([0.0, 5.0])
    gammas = np.array([0.05, 0.1, 0.25])
    taus = np.array([0.0, 0.042])
    x = filter_bank(t, t_u, u, gammas, taus)
    assert x.shape == (2, 3, t.size)
    for a, tau in enumerate(taus):
        for b, g in enumerate(gammas):
            # closed form evaluated independently; both are exact, so only rounding remains
            np.testing.assert_allclose(x[a, b], 5.0 * closed_step(t - 0.3037 - tau, g), atol=1e-12)


@pytest.mark.parametrize("n_changes", [5, 120])  # superposition path (<= 8 changes) and recursion path
def test_random_commands_match_matrix_exponential(n_changes):
    rng = np.random.default_rng(3)
    t_u = np.sort(rng.uniform(0.0, 1.5, n_changes))
    t_u[0] = 0.0
    u = rng.normal(size=n_changes) * 10
    t = np.sort(rng.uniform(0.0, 2.0, 150))
    t[0] = 0.0
    for g, tau in ((0.08, 0.0), (0.2, 0.0313)):
        x = filter_commands(t, t_u, u[:, None], g, tau)[:, 0]
        ref = expm_reference(t, t_u, u, g, tau)
        # both exact discretisations; the expm path accumulates ~1e-13 rounding over ~300 products
        np.testing.assert_allclose(x, ref, atol=1e-10 * np.max(np.abs(u)))


def test_zero_gamma_is_delayed_zero_order_hold():
    t_u = np.array([0.0, 0.1, 0.25, 0.4])
    u = np.array([[1.0, -2.0], [3.0, 0.0], [-1.0, 5.0], [2.0, 2.0]])
    t = np.linspace(0.003, 0.603, 61)  # no sample exactly on a change (ties are a rounding matter)
    x = filter_commands(t, t_u, u, gamma=[0.0, 0.0], dead_time=[0.0, 0.05])
    for j, tau in enumerate((0.0, 0.05)):
        k = np.searchsorted(t_u + tau, t, side="right") - 1  # held value, u[0] before the first
        np.testing.assert_array_equal(x[:, j], u[np.maximum(k, 0), j])


def test_filter_solves_its_ode():
    """The filter output solves x1' = (u - x1)/g, x2' = (x1 - x2)/g for a held command (solve_ivp)."""
    t_u = np.array([0.0, 0.2, 0.55])
    u = np.array([0.0, 1.0, -0.5])
    g = 0.07
    t = np.linspace(0.0, 1.0, 101)

    def held(tt: float) -> float:
        return u[np.searchsorted(t_u, tt, side="right") - 1]

    sol = solve_ivp(lambda tt, s: [(held(tt) - s[0]) / g, (s[0] - s[1]) / g], (0, 1), [0.0, 0.0],
                    t_eval=t, rtol=1e-10, atol=1e-12, max_step=0.002)
    x = filter_commands(t, t_u, u, g)[:, 0]
    # solve_ivp with rtol 1e-10 and steps bounded to 2 ms across the input jumps: ~1e-7 accuracy
    np.testing.assert_allclose(x, sol.y[1], atol=1e-6)


def test_double_pole_step_helper():
    t = np.linspace(-0.1, 1.0, 50)
    np.testing.assert_allclose(double_pole_step(t, 0.1), closed_step(t, 0.1), atol=1e-15)
    np.testing.assert_array_equal(double_pole_step(t, 0.0), (t >= 0).astype(float))


def test_filter_rejects_bad_input():
    with pytest.raises(DataError, match="strictly increasing"):
        filter_commands([0.0, 0.0, 1.0], [0.0, 1.0], [[1.0], [2.0]], 0.1)
    with pytest.raises(ShapeError, match="N_u"):
        filter_commands([0.0, 1.0], [0.0, 1.0], np.ones((3, 1)), 0.1)


# --------------------------------------------------------------------------- actuator fits
def _ode_response(t, t_u, u, gain, gamma, tau, offset=0.0):
    """Independent truth: the double pole integrated by solve_ivp, delayed command held."""
    def held(tt):
        k = np.searchsorted(t_u + tau, tt, side="right") - 1
        return u[max(k, 0)]

    sol = solve_ivp(lambda tt, s: [(held(tt) - s[0]) / gamma, (s[0] - s[1]) / gamma], (t[0], t[-1]),
                    [u[0], u[0]], t_eval=t, rtol=1e-10, atol=1e-10, max_step=0.004)
    return gain * sol.y[1] + offset


@pytest.mark.parametrize("offset", [False, True])
def test_fit_actuators_recovers_gain_gamma_dead_time(offset):
    rng = np.random.default_rng(7)
    t_u = np.arange(0.0, 3.0, 1 / 66.7)
    levels = rng.uniform(-800, 800, 7)
    u = levels[np.minimum((t_u / 0.45).astype(int), 6)]
    t = np.arange(0.0, 3.0, 0.005)
    truth = [(2.1e-3, 0.13, 0.021, 0.4 if offset else 0.0)]
    y = _ode_response(t, t_u, u, *truth[0])
    noise = 0.01 * np.std(y)
    y = y + rng.normal(scale=noise, size=y.size)
    fit = fit_actuators(t, y[:, None], t_u, u[:, None], gamma_grid=np.linspace(0.0, 0.3, 16),
                        dead_time_grid=np.linspace(0.0, 0.05, 6), offset=offset)
    # 1 % white noise on 600 samples of a well-excited record: gain and gamma to well under 1 %,
    # dead time to a fraction of a millisecond; bounds below are ~5x the scatter seen over seeds
    assert fit.gain[0] == pytest.approx(2.1e-3, rel=5e-3)
    assert fit.gamma[0] == pytest.approx(0.13, rel=1e-2)
    assert fit.dead_time[0] == pytest.approx(0.021, abs=1e-3)
    if offset:
        assert fit.offset[0] == pytest.approx(0.4, abs=0.02 * np.std(y))
    assert fit.fit_percent[0] > 95.0  # 1 % noise: the perfect model scores about 99 %
    assert fit.cost_landscape.shape == (1, 6, 16)


def test_fit_actuator_records_pools_records_and_skips_missing_outputs():
    """Three step records (one actuator's output lost in one, a dropout in another): pooled fit."""
    rng = np.random.default_rng(8)
    truth = [(2.1e-3, 0.13, 0.0, 101.3), (1.4e-3, 0.07, 0.0, 101.3)]  # kPa/tick, s, s, kPa (ambient)
    records = []
    for k, amp in enumerate((300.0, 600.0, 900.0)):
        t_u = np.arange(0.0, 2.0, 1 / 66.7)
        u = np.where(t_u[:, None] >= 0.3, [amp, -0.5 * amp], 0.0)
        t = np.arange(0.0, 2.0, 0.01)
        y = np.column_stack([_ode_response(t, t_u, u[:, j], *truth[j]) for j in range(2)])
        y = y + rng.normal(scale=0.005, size=y.shape)  # [kPa]
        if k == 0:
            y[:, 1] = np.nan  # this record lacks actuator 1's pressure
        if k == 1:
            y[50:60, 0] = np.nan  # a dropout
        records.append((t, y, t_u, u))
    fit = fit_actuator_records(records, gamma_grid=np.linspace(0.0, 0.3, 31), offset=True)
    # 5 Pa of noise against steps of 0.3-1.9 kPa over 400-600 samples: gains and gammas to ~0.1 %
    # (bounds ~5x that), the shared ambient offset to a few Pa
    np.testing.assert_allclose(fit.gain, [2.1e-3, 1.4e-3], rtol=5e-3)
    np.testing.assert_allclose(fit.gamma, [0.13, 0.07], rtol=1e-2)
    np.testing.assert_allclose(fit.offset, [101.3, 101.3], atol=0.01)
    # pooling is not averaging: one record alone gives a looser but consistent answer
    alone = fit_actuator_records(records[2:], gamma_grid=np.linspace(0.0, 0.3, 31), offset=True)
    np.testing.assert_allclose(alone.gamma, fit.gamma, rtol=2e-2)
    with pytest.raises(NotIdentifiableError, match="actuator 1: no record holds its output"):
        fit_actuator_records(records[:1])


def test_actuator_standard_errors_cover_the_truth():
    """Over seeded noisy records the 95 % intervals (+-1.96 std) hold the true gain, gamma, delay."""
    hits = {"gain": [], "gamma": [], "dead_time": []}
    t_u = np.arange(0.0, 3.0, 1 / 66.7)
    t = np.arange(0.0, 3.0, 0.01)
    truth = {"gain": 2.1e-3, "gamma": 0.13, "dead_time": 0.021}
    for seed in range(40):
        rng = np.random.default_rng(100 + seed)
        levels = rng.uniform(-800, 800, 7)
        u = levels[np.minimum((t_u / 0.45).astype(int), 6)]
        x = filter_commands(t, t_u, u[:, None], [truth["gamma"]], [truth["dead_time"]])[:, 0]
        y = truth["gain"] * x + rng.normal(scale=0.02, size=t.size)  # ~3 % of the output's spread
        fit = fit_actuators(t, y[:, None], t_u, u[:, None], gamma_grid=np.linspace(0.0, 0.3, 16),
                            dead_time_grid=np.linspace(0.0, 0.05, 6))
        for key in hits:
            est, sd = getattr(fit, key)[0], getattr(fit, f"{key}_std")[0]
            hits[key].append(abs(est - truth[key]) <= 1.96 * sd)
    # 40 trials at a true 95 %: below 85 % with probability ~1 % (binomial)
    for key, h in hits.items():
        assert np.mean(h) >= 0.85, (key, np.mean(h))
    assert fit.to_dict()["gamma_std_s"][0] == pytest.approx(fit.gamma_std[0])


def test_fit_actuators_refuses_constant_command():
    t = np.linspace(0, 1, 50)
    with pytest.raises(NotIdentifiableError, match="actuator 0: its command never changes"):
        fit_actuators(t, np.ones((50, 1)), t, np.full((50, 1), 3.0))


# --------------------------------------------------------------------------- step metrics
def test_step_metrics_critically_damped_double_pole():
    g = 0.1
    t = np.arange(0.0, 3.0, 1e-3)
    t_step = 0.5
    y = 2.0 + 3.0 * closed_step(t - t_step, g)  # from 2 to 5

    def cross(level: float) -> float:
        return brentq(lambda s: 1.0 - (1.0 + s / g) * math.exp(-s / g) - level, 1e-9, 2.0)

    m = step_metrics(t, y, t_step, y0=2.0, y_final_ref=5.0, tail_s=0.05)
    # linear interpolation between 1 ms samples of a curve with |y''| < 3/g^2: error < 1e-6 s
    assert m.rise_time == pytest.approx(cross(0.9) - cross(0.1), abs=1e-5)
    assert m.settling_time == pytest.approx(cross(0.98), abs=1e-5)
    # monotone response: only the tail mean's 1e-10 lag behind the last samples shows as overshoot
    assert m.overshoot_percent < 1e-6
    # the tail mean sits ~3*exp(-25) below 5: steady-state error negligible
    assert m.steady_state_error_percent < 1e-6
    assert m.to_dict()["rise_time_s"] == m.rise_time


def test_step_metrics_underdamped_second_order():
    zeta, wn = 0.3, 12.0
    wd = wn * math.sqrt(1 - zeta**2)
    phi = math.acos(zeta)

    def resp(s):
        s = np.asarray(s, float)
        return np.where(s >= 0, 1 - np.exp(-zeta * wn * s) * np.sin(wd * s + phi) / math.sqrt(1 - zeta**2), 0.0)

    t = np.arange(0.0, 6.0, 2e-4)
    m = step_metrics(t, 0.97 * resp(t - 0.2), 0.2, 0.0, 1.0, tail_s=0.2)
    # closed-form overshoot exp(-zeta pi / sqrt(1 - zeta^2)); the sampled peak is within
    # (wd * 2e-4)^2 / 2 relative of it
    assert m.overshoot_percent == pytest.approx(100 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2)), abs=1e-3)
    r10 = brentq(lambda s: float(resp(s)) - 0.1, 1e-6, math.pi / wd)
    r90 = brentq(lambda s: float(resp(s)) - 0.9, 1e-6, math.pi / wd)
    assert m.rise_time == pytest.approx(r90 - r10, abs=1e-5)
    # settling: last exit from the 2 % band, found by brentq on the closed form independently
    s = np.arange(1e-4, 5.8, 1e-3)
    e = np.abs(resp(s) - 1.0) - 0.02
    last = np.flatnonzero((e[:-1] > 0) & (e[1:] <= 0))[-1]
    ts = brentq(lambda x: abs(float(resp(x)) - 1.0) - 0.02, s[last], s[last + 1])
    assert m.settling_time == pytest.approx(ts, abs=1e-4)
    # y_ss = 0.97 (tail mean, decayed to exp(-zeta wn 5.6) ~ 1e-9): 3 % below the reference
    assert m.steady_state_error_percent == pytest.approx(3.0, abs=1e-4)


def test_step_metrics_table_and_errors():
    t = np.linspace(0, 2, 201)
    y = np.stack([closed_step(t - 0.1, 0.1), -closed_step(t - 0.1, 0.2)], axis=1)
    ms = step_metrics_table(t, y, 0.1, [0.0, 0.0], [1.0, -1.0])
    assert ms[0].rise_time < ms[1].rise_time  # the slower pole rises more slowly, also for a negative step
    with pytest.raises(DataError, match="does not move"):
        step_metrics(t, np.zeros_like(t), 0.1, 0.0, 1.0)


# --------------------------------------------------------------------------- real servos
def test_real_servos_goal_to_position(realdata):
    """Four Dynamixel servos of a real HSA robot, goal -> measured position, from the recorded staircase.

    The run twists the rods in 21-tick stairs every 2.4 s (logged at ~9.3 Hz); the servos follow
    with an error that grows with the twist (the rods load them: 4 ticks at the start, ~35 at
    2,000 ticks).  The part before the final 2,000-tick return (where the servo's speed limit
    takes over, outside the linear model) is fitted.
    """
    from sensing.io.hsa import read_hsa

    rec = read_hsa(realdata / "hsa-kinematic-model-tudelft" / "experiments" / "20221011_174514")
    g, p = rec["servo/goal_position"], rec["servo/present_position"]
    t = (g.t_ns - g.t_ns[0]) * 1e-9
    keep = t < 250.0
    t, u, y = t[keep], g.values[keep], p.values[keep]
    fit = fit_actuator_records([(t, y, t, u)], gamma_grid=np.linspace(0.0, 0.3, 31),
                               dead_time_grid=np.arange(0.0, 0.8, 0.02), offset=True)
    # the linear model explains the staircase (measured 98.4-98.6 %; the rest is 1-tick quantisation
    # and the stair-to-stair friction scatter)
    assert np.all(fit.fit_percent > 97.5)
    # four identical servos on identical rods: the same response (measured spread: gamma 9 ms,
    # dead time 32 ms, gain 0.2 %), within one log step for the delays
    assert np.ptp(fit.dead_time) < 0.108 and np.ptp(fit.gamma) < 0.05
    assert np.ptp(fit.gain) < 0.01
    # independent of the dynamics: the settled end of every stair against its goal is a line whose
    # slope is the static gain (the load-dependent error); the fit's gain agrees to 0.5 %
    # (measured 0.985-0.987 against 0.982-0.984)
    change = np.flatnonzero(np.any(np.diff(u, axis=0) != 0, axis=1))
    ends = change[change > 0]  # the last sample of each stair
    ok = np.all(np.isfinite(y[ends]), axis=1)
    for j in range(4):
        slope = np.polyfit(u[ends[ok], j], y[ends[ok], j], 1)[0]
        assert fit.gain[j] == pytest.approx(slope, rel=5e-3)


# --------------------------------------------------------------------------- whole-record filter, dead-time grid
def test_long_record_many_time_constants_matches_matrix_exponential():
    """A record thousands of time constants long (the superposition is rebased block by block) with
    dead times off the sample clock: every (dead time, gamma) row equals the expm propagation."""
    rng = np.random.default_rng(11)
    t_u = np.concatenate([[0.0], np.sort(rng.uniform(0.0, 30.0, 90))])
    u = rng.normal(size=t_u.size) * 100
    t = np.arange(0.0, 30.0, 0.05)
    taus = np.array([0.0, 0.0137, 0.3911])
    gammas = np.array([0.004, 0.03, 0.4])  # 30 s / 0.004 s = 7,500 time constants: ~38 blocks
    x = filter_bank(t, t_u, u, gammas, taus)
    for a, tau in enumerate(taus):
        for b, g in enumerate(gammas):
            ref = expm_reference(t, t_u, u, g, tau)
            # both exact; rounding of the rebased sums is ~200 eps of the command's changes
            np.testing.assert_allclose(x[a, b], ref, atol=1e-10 * np.max(np.abs(u)))


def _servo_record(seed: int, tau: float, duration: float = 10.0):
    rng = np.random.default_rng(seed)
    t_u = np.arange(0.0, duration, 0.02)
    edges = np.cumsum(rng.uniform(0.3, 1.2, 40))
    u = np.concatenate([[0.0], rng.uniform(-800, 800, edges.size)])[np.searchsorted(edges, t_u, side="right")]
    t = np.arange(0.0, duration, 0.01)
    y = _ode_response(t, t_u, u, 0.98, 0.09, tau) + rng.normal(scale=2.0, size=t.size)  # 2-tick noise
    return t, y, t_u, u


def test_default_dead_time_grid_finds_a_servo_delay():
    """A servo-like 0.39 s dead time is found with the default grid (0-1 s), within its interval."""
    t, y, t_u, u = _servo_record(21, 0.39)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # 0.39 s is inside the default grid: no edge warning
        fit = fit_actuators(t, y[:, None], t_u, u[:, None], offset=True)
    assert fit.dead_time_grid.max() == pytest.approx(1.0)
    # 95 % intervals of the fit's own standard errors hold the truth (seeded record)
    for est, sd, truth in ((fit.dead_time[0], fit.dead_time_std[0], 0.39), (fit.gamma[0], fit.gamma_std[0], 0.09),
                           (fit.gain[0], fit.gain_std[0], 0.98)):
        assert abs(est - truth) <= 1.96 * sd, (est, sd, truth)


def test_optimum_on_the_grid_edge_is_warned():
    t, y, t_u, u = _servo_record(22, 0.39)
    with pytest.warns(UserWarning, match=r"actuator 0: the best dead time 0\.2 s is the largest of dead_time_grid"):
        fit_actuators(t, y[:, None], t_u, u[:, None], dead_time_grid=np.linspace(0.0, 0.2, 11), offset=True)
