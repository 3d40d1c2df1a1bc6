"""Contact-force observers: model terms, residual against the simulator's truth, online = offline."""

from __future__ import annotations

import doctest

import numpy as np
import pytest
from scipy import signal

import sensing.contact.observer as observer_module
from sensing.contact.observer import (
    MomentumObserver,
    QuasiStaticObserver,
    actuator_efforts,
    load_params,
    model_terms,
)
from sysid.errors import DataError, FileFormatError, ParameterError, ShapeError
from sysid.identify.output_error import rest_state
from sysid.model.params import arm_001, arm_002
from sysid.model.planar import PlanarPCC
from sysid.simulate.contact import PointForcePulse
from sysid.simulate.integrator import random_steps, simulate


def lowpass(t: np.ndarray, x: np.ndarray, gain: float) -> np.ndarray:
    """r' = K (x - r), r(0) = 0, with x zero-order held between samples (scipy, exact ZOH)."""
    sys = signal.StateSpace([[-gain]], [[gain]], [[1.0]], [[0.0]])
    return np.stack([signal.lsim(sys, x[:, i], t, interp=False)[1] for i in range(x.shape[1])], axis=1)


def beta_from_model(params, sim) -> np.ndarray:
    """tau_act + C^T qd - G - K q from the numpy model and the simulator's own tau_act: what the
    momentum observer integrates by the trapezoidal rule (the damping torque it integrates exactly,
    through D q)."""
    m = PlanarPCC(params)
    c = m.coriolis(sim.q, sim.qd)
    return (sim.tau_act + np.einsum("...ji,...j->...i", c, sim.qd) - m.gravity(sim.q)
            - m.stiffness_torque(sim.q))


def residual_bound(params, sim, gain: float, edges: list[float]) -> np.ndarray:
    """Discretisation bound of |r - lowpass(tau_ext)| per segment, from the simulator's signals.

    The residual sees the mean of tau_ext over each step with beta integrated by the trapezoidal
    rule; the reference holds tau_ext at the left sample.  Where the fast modes of the arm settle
    within one sample (a force or effort jump), beta jumps and the trapezoid errs by at most half
    the jump; elsewhere the two inputs differ by at most the change of tau_ext over a step.  A
    first-order low-pass with unit DC gain passes at most (1 - exp(-K h)) of a one-step error and
    at most the largest input error overall, so
    ``|error| <= (1 - exp(-K h)) max|d beta| / 2 + max|d tau_ext| (steps without a force edge)``.
    """
    h = float(np.median(np.diff(sim.t)))
    db = np.abs(np.diff(beta_from_model(params, sim), axis=0)).max(axis=0)
    dtau = np.abs(np.diff(sim.tau_ext, axis=0))
    for te in edges:
        k = int(np.searchsorted(sim.t, te - 1e-12))
        dtau[max(k - 1, 0):k + 1] = 0.0  # the jump itself is exact in both (both hold it from t_k)
    return -np.expm1(-gain * h) * db / 2 + dtau.max(axis=0)


# ------------------------------------------------------------------------------------------- model terms
@pytest.mark.parametrize("params", [arm_001(), arm_002()], ids=["001 torques level", "002 tendons gravity"])
def test_model_terms_match_the_numpy_model(params):
    rng = np.random.default_rng(0)
    n, m = params.n_segments, params.n_actuators
    q = rng.uniform(-1.5, 1.5, (40, n))
    q[0] = 0.0  # the straight arm (series branch of sinc)
    q[1, 2] = 1e-9
    qd = rng.normal(size=q.shape)
    e = rng.normal(scale=0.3, size=(40, m))
    model = PlanarPCC(params)
    y, beta = model_terms(params, q, qd, e)
    # the momentum observer differences p + D q and integrates beta without the damping torque
    p_ref = model.momentum(q, qd) + params.damping * q
    c = model.coriolis(q, qd)
    beta_ref = (model.actuation(q, e) + np.einsum("...ji,...j->...i", c, qd) - model.gravity(q)
                - model.stiffness_torque(q))
    # two independent formulations in double precision: agreement to 1e-12 of the largest value
    np.testing.assert_allclose(y, p_ref, rtol=0, atol=1e-12 * np.abs(p_ref).max())
    np.testing.assert_allclose(beta, beta_ref, rtol=0, atol=1e-12 * np.abs(beta_ref).max())
    y_qs, beta_qs = model_terms(params, q, qd, e, quasi_static=True)
    np.testing.assert_allclose(y_qs, params.damping * q, rtol=1e-15, atol=0)
    qs_ref = model.actuation(q, e) - model.gravity(q) - model.stiffness_torque(q)
    np.testing.assert_allclose(beta_qs, qs_ref, rtol=0, atol=1e-12 * np.abs(qs_ref).max())


def test_coriolis_transpose_term_is_the_kinetic_energy_gradient():
    # C^T qd = dT/dq (Lagrange): central differences of the model's kinetic energy
    params = arm_001()
    rng = np.random.default_rng(1)
    q = rng.uniform(-1.0, 1.0, 5)
    qd = rng.normal(size=5)
    model = PlanarPCC(params)
    h = 1e-6
    grad = np.array([(model.energy(q + h * ei, qd)[0] - model.energy(q - h * ei, qd)[0]) / (2 * h)
                     for ei in np.eye(5)])
    e = np.zeros((1, 5))
    _, b = model_terms(params, q[None], qd[None], e)
    _, b0 = model_terms(params, q[None], np.zeros((1, 5)), e)
    ct = b[0] - b0[0]  # beta(qd) - beta(0) = C^T qd (beta leaves the damping to y = p + D q)
    # central differences: O(h^2) truncation ~ 1e-12 relative, round-off ~ eps T / h ~ 1e-10
    np.testing.assert_allclose(ct, grad, rtol=0, atol=1e-8 * np.abs(grad).max())


# ------------------------------------------------------------------------------------------- residual vs truth
CASES = {
    "001": (arm_001(), 600.0, 3, (0.05, -0.3), 1000.0),
    "002": (arm_002(), 5.0, 4, (0.5, -2.0), 500.0),
}


@pytest.fixture(scope="module", params=list(CASES))
def pulse_run(request):
    params, amp, seg, force, rate = CASES[request.param]
    m = params.n_actuators
    t_u, u = random_steps(4.0, 66.7, 0.7, -amp, amp, m, seed=2)
    u[t_u < 0.3] = 0.0  # start at rest in the static equilibrium
    pulse = PointForcePulse(seg, float(params.lengths[seg]), 1.5, 2.7, force)
    sim = simulate(params, t_u, u, external=[pulse], output_rate_hz=rate, rtol=1e-9, atol=1e-11,
                   q0=rest_state(params, np.zeros(m)))
    return params, t_u, u, sim, [1.5, 2.7]


def test_momentum_residual_is_the_lowpass_of_the_true_external_torque(pulse_run):
    params, t_u, u, sim, edges = pulse_run
    gain = 50.0
    res = MomentumObserver(params, gain=gain).run(sim.t, sim.q, sim.qd, t_u, u)
    ref = lowpass(sim.t, sim.tau_ext, gain)
    err = np.abs(res.tau_ext - ref).max(axis=0)
    bound = residual_bound(params, sim, gain, edges)
    # 1.5 x the discretisation bound (its jump term assumes one clean jump per step) plus the
    # integrator's error (rtol 1e-9: ~1e-9 of the largest torque)
    tol = 1.5 * bound + 1e-8 * np.abs(sim.tau_ext).max()
    assert np.all(err <= tol), (err, tol)
    # and the test is not vacuous: the pulse is large against the tolerance
    assert np.abs(ref).max() > 10 * tol.max()


def test_true_params_without_contact_give_a_residual_near_zero():
    params = arm_001()
    t_u, u = random_steps(6.0, 66.7, 0.4, -700, 700, 5, seed=4)
    u[t_u < 0.3] = 0.0
    sim = simulate(params, t_u, u, output_rate_hz=500.0, rtol=1e-9, atol=1e-11)
    res = MomentumObserver(params, gain=30.0).run(sim.t, sim.q, sim.qd, t_u, u)
    bound = residual_bound(params, sim, 30.0, [])
    # no external force: the residual is discretisation error only (bound as above, x1.5)
    assert np.all(np.abs(res.tau_ext).max(axis=0) <= 1.5 * bound + 1e-9)
    # against the commanded torques (~0.15 N m) it is negligible
    assert np.abs(res.tau_ext).max() < 1e-3 * np.abs(sim.tau_act).max()


def test_quasi_static_residual_on_an_arm_with_negligible_inertia():
    # masses 1e-4 of 001's: inertial time constants ~1e-5 s, so D q' = ... + tau_ext holds
    params = arm_001().replace(masses=0.034e-4)
    t_u, u = random_steps(3.0, 66.7, 0.5, -600, 600, 5, seed=5)
    u[t_u < 0.3] = 0.0
    pulse = PointForcePulse(2, 0.063, 1.0, 2.0, (0.1, 0.25))
    sim = simulate(params, t_u, u, external=[pulse], output_rate_hz=1000.0, rtol=1e-9, atol=1e-11)
    gain = 40.0
    res = QuasiStaticObserver(params, gain=gain).run(sim.t, sim.q, t_u, u)
    ref = lowpass(sim.t, sim.tau_ext, gain)
    err = np.abs(res.tau_ext - ref).max()
    # same discretisation bound as the momentum residual with beta -> tau - G - K q (D q' jumps
    # with the force); inertia contributes below 1e-4 of the pulse
    peak = np.abs(sim.tau_ext).max()
    assert err < 0.5 * (-np.expm1(-gain * 1e-3)) * peak + 2e-3 * peak
    assert np.abs(ref).max() > 0.9 * peak


def test_quasi_static_observer_sees_the_inertia_it_neglects():
    # on 001 itself (B/D ~ 50 ms) the quasi-static estimate departs from tau_ext at force edges:
    # the documented limit of the model, checked so a regression to "always exact" is caught
    params = arm_001()
    t_u, u = random_steps(3.0, 66.7, 0.5, 0, 0, 5, seed=5)
    pulse = PointForcePulse(4, 0.063, 1.0, 2.0, (0.0, 0.3))
    sim = simulate(params, t_u, u, external=[pulse], output_rate_hz=1000.0, rtol=1e-9, atol=1e-11)
    qs = QuasiStaticObserver(params, gain=40.0).run(sim.t, sim.q, t_u, u).tau_ext
    mo = MomentumObserver(params, gain=40.0).run(sim.t, sim.q, sim.qd, t_u, u).tau_ext
    ref = lowpass(sim.t, sim.tau_ext, 40.0)
    assert np.abs(mo - ref).max() < 0.05 * np.abs(qs - ref).max()


def test_efforts_from_commands_match_the_simulator():
    params = arm_001().replace(actuation_dead_time=[0.01, 0.0, 0.02, 0.005, 0.0])
    t_u, u = random_steps(2.0, 66.7, 0.2, -600, 600, 5, seed=6)
    sim = simulate(params, t_u, u, output_rate_hz=500.0, rtol=1e-10, atol=1e-12)
    e = actuator_efforts(params, sim.t, t_u, u)
    # both integrate the same double pole exactly; the simulator's filter states carry its
    # tolerance (atol 1e-12 effort units, rtol 1e-10 of ~0.15 N m)
    np.testing.assert_allclose(e, sim.effort, rtol=0, atol=1e-9)


@pytest.mark.parametrize("params", [
    arm_001().replace(actuation_dead_time=[0.013, 0.0, 0.02, 0.0071, 0.0]), arm_002()],
    ids=["001 double poles, dead times", "002 pass-through"])
def test_efforts_equal_the_actuator_module(params):
    from sysid.identify.actuator import filter_commands

    m = params.n_actuators
    t_u, u = random_steps(3.0, 66.7, 0.05, -600, 600, m, seed=10)
    t_u = t_u + 0.4  # commands start after the first sample: held at u[0] before it
    t = np.linspace(0.0, 4.0, 1777)
    ref = filter_commands(t, t_u, u, params.actuation.gamma, params.actuation.dead_time) * params.actuation.gain
    # the same exact discretisation, compiled: agreement to round-off of ~600 x 2.5e-4 N m
    np.testing.assert_allclose(actuator_efforts(params, t, t_u, u), ref, rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------------------- online = offline
def _online(obs, t, q, qd, t_u, u, quasi=False):
    if quasi:
        obs.reset(t[0], q[0], u0=u[0])
    else:
        obs.reset(t[0], q[0], qd[0], u0=u[0])
    out = np.zeros_like(q)
    iu = 1
    for k in range(1, t.size):
        while iu < t_u.size and t_u[iu] <= t[k]:
            obs.push_command(t_u[iu], u[iu])
            iu += 1
        out[k] = obs.step(t[k], q[k]) if quasi else obs.step(t[k], q[k], qd[k])
    return out


@pytest.mark.parametrize("quasi", [False, True], ids=["momentum", "quasi-static"])
def test_online_steps_equal_the_offline_run(quasi):
    params = arm_001().replace(actuation_dead_time=[0.013, 0.0, 0.02, 0.0071, 0.0])
    t_u, u = random_steps(3.0, 66.7, 0.05, -600, 600, 5, seed=7)
    rng = np.random.default_rng(8)
    t = np.cumsum(rng.uniform(0.5e-3, 1.5e-3, 2500))  # uneven sampling
    t = t[t <= 3.0]
    t[0] = 0.0
    # a force pulse keeps the residual well away from zero (without it only discretisation is left)
    sim = simulate(params, t_u, u, 3.0, t_out=t, external=[PointForcePulse(3, 0.063, 1.0, 2.0, (0.1, -0.2))])
    cls = QuasiStaticObserver if quasi else MomentumObserver
    obs = cls(params, gain=[20.0, 30.0, 40.0, 50.0, 60.0])
    off = obs.run(sim.t, sim.q, t_u, u) if quasi else obs.run(sim.t, sim.q, sim.qd, t_u, u)
    on = _online(obs, sim.t, sim.q, sim.qd, t_u, u, quasi=quasi)
    # the brief: the same numbers; both evaluate the same terms, the efforts by two exact filter
    # implementations (superposition or event recursion vs online event recursion): 1e-12 N m
    np.testing.assert_allclose(on, off.tau_ext, rtol=0, atol=1e-12)
    assert np.abs(off.tau_ext).max() > 1e-3  # not trivially zero: the pulse's torque
    np.testing.assert_allclose(obs.effort, off.effort[-1], rtol=0, atol=1e-14)


def test_online_with_measured_efforts_equals_offline():
    params = arm_002()
    t_u, u = random_steps(1.0, 66.7, 0.1, -5, 5, 3, seed=9)
    sim = simulate(params, t_u, u, output_rate_hz=500.0)
    obs = MomentumObserver(params, gain=25.0)
    off = obs.run(sim.t, sim.q, sim.qd, effort=sim.effort)
    obs.reset(sim.t[0], sim.q[0], sim.qd[0], effort0=sim.effort[0])
    on = np.array([np.zeros(6)] + [obs.step(sim.t[k], sim.q[k], sim.qd[k], effort=sim.effort[k])
                                   for k in range(1, sim.t.size)])
    np.testing.assert_allclose(on, off.tau_ext, rtol=0, atol=1e-12)  # identical arithmetic


def test_step_with_a_command_equals_push_then_step():
    params = arm_001()
    a, b = MomentumObserver(params), MomentumObserver(params)
    q0 = np.zeros(5)
    for obs in (a, b):
        obs.reset(0.0, q0, q0, u0=np.zeros(5))
    u1 = np.full(5, 300.0)
    ra = a.step(0.01, q0, q0, u=u1)
    b.push_command(0.01, u1)
    rb = b.step(0.01, q0, q0)
    np.testing.assert_array_equal(ra, rb)


# ------------------------------------------------------------------------------------------- errors
def test_errors_say_what_is_wrong():
    params = arm_001()
    t = np.arange(10) * 0.01
    q = np.zeros((10, 5))
    with pytest.raises(ParameterError, match="gain"):
        MomentumObserver(params, gain=0.0)
    with pytest.raises(ParameterError, match="gain"):
        MomentumObserver(params, gain=[1.0, 2.0])
    obs = MomentumObserver(params)
    with pytest.raises(ShapeError, match="another arm"):
        obs.run(t, np.zeros((10, 3)), np.zeros((10, 3)), [0.0], np.zeros((1, 5)))
    with pytest.raises(ShapeError, match="another arm"):
        obs.run(t, q, q, [0.0], np.zeros((1, 4)))
    with pytest.raises(DataError, match="no actuator commands"):
        obs.run(t, q, q)
    bad = q.copy()
    bad[4, 1] = np.nan
    with pytest.raises(DataError, match="NaN"):
        obs.run(t, bad, q, [0.0], np.zeros((1, 5)))
    with pytest.raises(DataError, match="strictly increasing"):
        obs.run(t[::-1], q, q, [0.0], np.zeros((1, 5)))
    with pytest.raises(DataError, match="reset"):
        obs.step(0.1, q[0], q[0])
    obs.reset(0.0, q[0], q[0], u0=np.zeros(5))
    obs.step(0.01, q[0], q[0])
    with pytest.raises(DataError, match="time must increase"):
        obs.step(0.01, q[0], q[0])
    with pytest.raises(DataError, match="before the last step"):
        obs.push_command(0.005, np.ones(5))
    with pytest.raises(ShapeError, match=r"\(5,\)"):
        obs.step(0.02, np.zeros(3), np.zeros(3))
    with pytest.raises(ParameterError, match="damping > 0"):
        QuasiStaticObserver(params.replace(damping=0.0))
    with pytest.raises(FileFormatError, match="no such params file"):
        MomentumObserver("does/not/exist/params.toml")
    with pytest.raises(ParameterError, match="params.toml"):
        load_params(42)


def test_params_load_from_a_toml_file(tmp_path):
    path = tmp_path / "params.toml"
    path.write_text(arm_001().to_toml(), encoding="utf-8")
    assert MomentumObserver(path).params == arm_001()


def test_docstring_examples():
    failures, _ = doctest.testmod(observer_module, optionflags=doctest.ELLIPSIS)
    assert failures == 0
