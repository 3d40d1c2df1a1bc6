"""Spatial controllers: allocation against its optimality conditions, the pre-compensator against
scipy's bilinear transform, and closed loops on the 3D simulator against the plant's static
equilibrium (solved here by Newton on the numpy model, independent of the simulator)."""

from __future__ import annotations

import numpy as np
import pytest

from sysid.control.controllers import InputFilter
from sysid.control.spatial_closed_loop import impedance_stiffness, simulate_spatial_closed_loop
from sysid.control.spatial_control import (
    ActuatorPrecompensator,
    SpatialCurvatureController,
    SpatialImpedanceController,
    allocate,
    blend_reference,
    model_terms,
)
from sysid.errors import ParameterError
from sysid.model.params import arm_001
from sysid.model.spatial import SpatialPCC
from sysid.model.spatial_params import SpatialActuation, sopra_like

D = 0.012  # chamber distance of sopra_like [m]
Q_BENT = np.array([0.12 * D, 0.08 * D, 0.03, -0.1 * D, 0.15 * D, 0.03])
"""A 3D configuration (both segments bent out of any one plane) whose chambers all stay pressurised."""
Q_START = np.array([0.0, 0.0, 0.02, 0.0, 0.0, 0.02])
LIMITS = (0.0, 3.0)  # [bar]
POLE = 0.01  # [s] the double pole the pre-compensator leaves in place of the 0.05-s actuators


def plant():
    return sopra_like(2)


def model_10pct():
    """The plant's parameters 10 % off, with mixed signs (as an identification might leave them)."""
    p = plant()
    return p.replace(bending_stiffness=p.bending_stiffness * [1.1, 0.9],
                     elongation_stiffness=p.elongation_stiffness * [0.9, 1.1], masses=p.masses * [1.1, 0.9],
                     bending_damping=p.bending_damping * 1.1, elongation_damping=p.elongation_damping * 0.9,
                     actuation_gamma=p.actuation.gamma * 1.1,
                     actuation_gain=p.actuation.gain * np.tile([1.1, 0.9, 1.0], 2))


def newton(fun, q0, steps=30):
    """Root of ``fun (6,) -> (6,)`` by Newton with central-difference Jacobians."""
    q = np.array(q0, dtype=float)
    for _ in range(steps):
        f = fun(q)
        jac = np.empty((q.size, q.size))
        for j in range(q.size):
            e = np.zeros(q.size)
            e[j] = 1e-7
            jac[:, j] = (fun(q + e) - fun(q - e)) / 2e-7
        dq = np.linalg.solve(jac, -f)
        q = q + dq
        if np.abs(dq).max() < 1e-15:
            break
    return q, jac


# ----------------------------------------------------------------------------- no simulation
def test_model_terms_equal_the_model_one_by_one():
    arm = SpatialPCC(plant())
    rng = np.random.default_rng(3)
    q, qd, v = Q_BENT + rng.normal(size=6) * 1e-3, rng.normal(size=6) * 0.05, rng.normal(size=6)
    b, cv, g = model_terms(arm, q, qd, v)
    # the same formulas evaluated once: round-off only
    np.testing.assert_allclose(b, arm.inertia(q), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(cv, arm.coriolis(q, qd) @ v, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(g, arm.gravity(q), rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("per_segment", [3, 4])
def test_allocation_reproduces_a_feasible_request_within_bounds(per_segment):
    p = plant().replace(actuation=SpatialActuation.chambers(2, per_segment, radius_m=0.012, area_m2=5e-5, gain=1e5))
    arm = SpatialPCC(p)
    a = arm.actuation_matrix(Q_BENT) * p.actuation.gain
    rng = np.random.default_rng(0)
    for _ in range(5):
        u_true = rng.uniform(0.2, 2.8, size=p.n_actuators)
        tau = a @ u_true
        al = allocate(a, tau, 0.0, 3.0)
        assert al.feasible and not al.saturated
        assert np.all(al.command >= 0.0) and np.all(al.command <= 3.0)
        # A(q) u = tau: exact up to round-off of a 6 x m solve
        np.testing.assert_allclose(a @ al.command, tau, rtol=1e-9, atol=1e-9 * np.abs(tau).max())
        if per_segment == 3:  # a square, invertible A: the solution is unique
            np.testing.assert_allclose(al.command, u_true, rtol=1e-9)


def test_infeasible_request_gives_the_bounded_least_squares_optimum():
    """Bending with no elongation needs a negative pressure: the fit sits on the bounds and
    satisfies the KKT conditions of min |W (A u - tau)|^2 over the box."""
    p = plant()
    arm = SpatialPCC(p)
    a = arm.actuation_matrix(np.zeros(6)) * p.actuation.gain
    q = np.array([0.2 * D, 0.0, 0.0, 0.0, -0.2 * D, 0.0])
    tau = p.stiffness_diagonal() * q + arm.gravity(q)
    w = 1.0 / p.stiffness_diagonal()
    al = allocate(a, tau, 0.0, 3.0, weights=w, regularisation=0.0)
    assert al.saturated and np.any(al.at_bound)
    u = al.command
    assert np.all(u >= 0.0) and np.all(u <= 3.0)
    grad = a.T @ (w**2 * (a @ u - tau))
    scale = np.abs(a.T @ (w**2 * tau)).max()
    low, high = u <= 1e-12, u >= 3.0 - 1e-12
    # KKT: no descent direction inside the box (bvls is exact: round-off of the 6x6 problem)
    assert np.all(grad[low] >= -1e-9 * scale)
    assert np.all(grad[high] <= 1e-9 * scale)
    np.testing.assert_allclose(grad[~low & ~high], 0.0, atol=1e-9 * scale)


def test_saturation_is_reported_and_freezes_the_integral():
    p = plant()
    bad = np.array([0.2 * D, 0.0, 0.0, 0.0, -0.2 * D, 0.0])  # not realisable: needs negative pressure
    c = SpatialCurvatureController(p, bad, integral_gain=p.stiffness_diagonal(), command_limits=LIMITS)
    u = c(0.0, np.zeros(6), np.zeros(6))
    assert c.n_saturated == 1 and c.last_allocation.saturated
    assert np.all(u >= LIMITS[0]) and np.all(u <= LIMITS[1])
    np.testing.assert_array_equal(c.integral, 0.0)  # conditional integration: not advanced
    with pytest.raises(ParameterError, match="command_limits"):
        SpatialCurvatureController(p, bad, command_limits=(1.0, 0.0))


def test_precompensator_equals_scipy_bilinear_and_the_planar_filter():
    """The closed-form Tustin biquad against scipy's cont2discrete (inside the planar InputFilter)."""
    arm = arm_001()
    planar = InputFilter(arm, 0.015)
    mine = ActuatorPrecompensator(arm.actuation.gamma, 0.015)
    # the planar filter also divides by the gain alpha; both are the same biquad otherwise
    np.testing.assert_allclose(mine.b, planar.b * arm.actuation.gain[:, None], rtol=1e-10)
    np.testing.assert_allclose(mine.a, planar.a, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(mine.dc_gain(), 1.0, rtol=1e-12)
    # low frequency: the discrete response approaches (gamma s + 1)^2 / (tau_f s + 1)^2 (Tustin warp ~ (wT)^2)
    w = np.array([0.5])
    s = 1j * w
    g = arm.actuation.gamma
    want = (g * s + 1) ** 2 / (5 * 0.015 * s + 1) ** 2
    np.testing.assert_allclose(mine.frequency_response(w)[0], want, rtol=1e-3)


# ----------------------------------------------------------------------------- closed loop
def test_exact_model_pd_feedforward_holds_the_equilibrium_exactly():
    """Started at rest at a constant 3D reference, PD + feedforward with the plant's own parameters
    commands the efforts of the plant's static equilibrium K q + G(q) = A e, and q stays put."""
    p = plant()
    arm = SpatialPCC(p)
    c = SpatialCurvatureController(p, Q_BENT, stiffness_gain=0.1 * p.stiffness_diagonal(),
                                   damping_gain=0.5 * p.damping_diagonal(), command_limits=LIMITS,
                                   filter_pole_s=POLE)
    res = simulate_spatial_closed_loop(p, c, 0.5, q0=Q_BENT, rtol=1e-8, atol=1e-10)
    # nothing moves: only round-off of the integrator at rest (atol 1e-10 m)
    np.testing.assert_allclose(res.q, np.broadcast_to(Q_BENT, res.q.shape), atol=1e-10)
    want = np.linalg.solve(arm.actuation_matrix(Q_BENT), p.stiffness_diagonal() * Q_BENT + arm.gravity(Q_BENT))
    np.testing.assert_allclose(res.effort[-1], want, rtol=1e-9)  # the static equation, round-off only
    assert not res.saturated.any()


def test_tracking_with_a_10pct_model_converges_to_the_predicted_equilibrium_and_integral_removes_it():
    """A 3D minimum-jerk move then a hold.  Without integral action the plant settles where its
    static equation meets the controller's static law (solved here); with it, on the reference."""
    p, m = plant(), model_10pct()
    P, M = SpatialPCC(p), SpatialPCC(m)
    ref = blend_reference(Q_START, Q_BENT, 0.1, 0.8)

    def law(q):  # eq. (12) at rest on the held reference, the model's terms (K_p = K_d = 0)
        return m.stiffness_diagonal() * Q_BENT + M.gravity(q)

    def through_actuators(q):  # the plant's effort when the model allocates law(q) (square A)
        u = np.linalg.solve(M.actuation_matrix(q) * m.actuation.gain, law(q))
        return P.actuation_matrix(q) @ (p.actuation.gain * u)

    q_pred, jac = newton(lambda q: p.stiffness_diagonal() * q + P.gravity(q) - through_actuators(q), Q_BENT)
    static_error = np.abs(q_pred - Q_BENT).max()

    runs = {}
    for gi in (0.0, 3.0):
        c = SpatialCurvatureController(m, ref, integral_gain=gi * m.stiffness_diagonal(), command_limits=LIMITS,
                                       filter_pole_s=POLE)
        runs[gi] = simulate_spatial_closed_loop(p, c, 2.0, q0=Q_START)
        assert not runs[gi].saturated.any()
    # the estimate is meaningful: the 10 % errors move the equilibrium by millimetres
    assert static_error > 1e-3
    # I_q = 0: settled 1.1 s after the move (the slowest free mode, seg.-1 bending, decays at
    # zeta w ~ 10 /s); measured 1e-6 m here, so 2e-5 m is 20x that and 100x below the effect
    np.testing.assert_allclose(runs[0.0].q[-1], q_pred, atol=2e-5)
    # I_q = 3 K/s: the integral's slowest mode decays at lambda = min eig((dF/dq)^-1 A I_q) (the
    # plant's static stiffness against the integral gain); exp(-lambda 1.1 s) bounds what is left
    phi = P.actuation_matrix(Q_BENT) * p.actuation.gain @ np.linalg.inv(
        M.actuation_matrix(Q_BENT) * m.actuation.gain)
    lam = np.linalg.eigvals(np.linalg.solve(jac, phi * (3.0 * m.stiffness_diagonal()))).real.min()
    bound = 3.0 * static_error * np.exp(-lam * 1.1)  # x3 for the transient's own overshoot
    assert bound < 0.2 * static_error
    assert np.abs(runs[3.0].q[-1] - Q_BENT).max() < bound


def test_impedance_tip_displacement_equals_the_commanded_compliance():
    """A known force steps on at the tip: with the plant's parameters the tip moves by K_c^-1 f in
    all three directions (2 segments x 3 chambers actuate all 6 coordinates)."""
    p = plant()
    f = np.array([0.3, 0.06, -0.05])
    kc = np.diag([300.0, 30.0, 30.0])
    run = impedance_stiffness(p, p, Q_BENT, f, stiffness=kc, damping=1.0, t_load=0.8, duration_s=2.0,
                              window_s=0.1, command_limits=LIMITS, filter_pole_s=POLE)
    assert run.saturated_fraction == 0.0
    np.testing.assert_allclose(run.expected_displacement, np.linalg.solve(kc, f), rtol=1e-14)
    # statics are exact (Jbar^T N^T = 0); what is left is the settling 1.2 s after the step
    # (measured 9e-5 relative): 1e-3 of the 2.8-mm displacement
    np.testing.assert_allclose(run.displacement, run.expected_displacement,
                               atol=1e-3 * np.linalg.norm(run.expected_displacement))


def test_impedance_with_a_10pct_model_settles_at_the_plant_equilibrium():
    """With model errors the displacement leaves K_c^-1 f by the static mismatch, which the plant's
    static equation under the controller's static law predicts."""
    p, m = plant(), model_10pct()
    P, M = SpatialPCC(p), SpatialPCC(m)
    f = np.array([0.3, 0.06, -0.05])
    kc = np.diag([300.0, 30.0, 30.0])
    ctrl = SpatialImpedanceController(m, M.tip(Q_BENT), stiffness=kc, nullspace_reference=Q_BENT)

    def residual(q, force):
        ctrl.reset()
        u = np.linalg.solve(M.actuation_matrix(q) * m.actuation.gain, ctrl.torque(0.0, q, np.zeros(6)))
        return (p.stiffness_diagonal() * q + P.gravity(q) - P.actuation_matrix(q) @ (p.actuation.gain * u)
                - P.external_force(q, force, 1, 1.0))

    q0, _ = newton(lambda q: residual(q, np.zeros(3)), Q_BENT)
    q1, _ = newton(lambda q: residual(q, f), q0)
    predicted = P.tip(q1) - P.tip(q0)
    run = impedance_stiffness(p, m, Q_BENT, f, stiffness=kc, damping=1.0, t_load=1.0, duration_s=2.2,
                              window_s=0.1, command_limits=LIMITS, filter_pole_s=POLE)
    # the mismatch is real (the gains alone are 10 % off) ...
    assert np.linalg.norm(predicted - run.expected_displacement) > 0.05 * np.linalg.norm(run.expected_displacement)
    # ... and the loop lands on the prediction up to the settling left after 1.2 s (as above)
    np.testing.assert_allclose(run.displacement, predicted, atol=1e-3 * np.linalg.norm(predicted))


class _Schedule:
    """An open-loop 'controller' replaying fixed commands, one row per period."""

    def __init__(self, u: np.ndarray, period: float) -> None:
        self.u, self.T, self.k = u, period, 0

    def __call__(self, t, q, qd):
        out = self.u[self.k]
        self.k += 1
        return out


@pytest.mark.parametrize("dead_time", [0.0, 0.015])
def test_periods_chain_into_one_continuous_simulation(dead_time):
    """Arm and actuator-filter states carry over: K restarted periods equal one run of K periods."""
    from sysid.simulate.spatial import simulate_spatial

    p = plant().replace(actuation_dead_time=dead_time)
    rng = np.random.default_rng(2)
    n_per, period = 40, 0.01
    u = rng.uniform(0.3, 1.5, (n_per, p.n_actuators))
    res = simulate_spatial_closed_loop(p, _Schedule(u, period), n_per * period, q0=Q_BENT, rtol=1e-9, atol=1e-11)
    ref = simulate_spatial(p, np.arange(n_per) * period, u, n_per * period, t_out=res.t, q0=Q_BENT,
                           rtol=1e-9, atol=1e-11)
    # the same ODE with the same breaks, both to rtol 1e-9 (measured 3e-13 m, 7e-11 m/s): 1e-10 m is
    # still 1e-8 of the ~1e-2 m motion
    np.testing.assert_allclose(res.q, ref.q, atol=1e-10)
    np.testing.assert_allclose(res.qd, ref.qd, atol=1e-8)
    np.testing.assert_allclose(res.effort, ref.effort, rtol=1e-7)
