"""The simulator against independent references.

References: the numpy model :class:`sysid.model.planar.PlanarPCC` (a separate formulation of the same
equations), scipy's Radau on a plain numpy right-hand side, closed-form linear responses, the exact
double-pole filter of :mod:`sysid.identify.actuator`, conservation of energy, and statics.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from sysid.errors import DataError, ParameterError, ShapeError
from sysid.identify.actuator import filter_commands
from sysid.model.params import Actuation, ArmParams, arm_001, arm_002
from sysid.model.planar import PlanarPCC
from sysid.simulate import kernels as kern
from sysid.simulate.contact import PointForcePulse, Wall, pack_external
from sysid.simulate.integrator import (
    pack_model,
    random_steps,
    simulate,
    simulate_batch,
    step_commands,
)


def _one_segment(gamma: float) -> ArmParams:
    """One segment of 001's arm (L, mu, k, d, alpha of segment 1)."""
    return ArmParams(
        n_segments=1, lengths=0.063, masses=0.034, stiffness=0.56, damping=0.1066,
        actuation=Actuation(kind="segment_torque", gain=[0.16e-3], gamma=[gamma], command_unit="tick"),
    )


def _kernel_fd(params: ArmParams, q, qd, e, f=None, point=None) -> np.ndarray:
    seg, act, glob = pack_model(params)
    ext = [] if f is None else [PointForcePulse(point[0], point[1], -np.inf, np.inf, f)]
    pulses, walls, contacts = pack_external(ext, params).arrays
    out = np.empty(params.n_segments)
    ok = kern.forward_dynamics(np.asarray(q, float), np.asarray(qd, float), np.asarray(e, float), seg, act, glob,
                               pulses, walls, contacts, np.ones(len(ext)), np.zeros(params.n_segments), out)
    assert ok
    return out


# ----------------------------------------------------------------------------- the compiled model
@pytest.mark.parametrize("params", [arm_001(), arm_002(), arm_002(gravity=(4.0, -9.81))],
                         ids=["001-torque", "002-tendon-gravity", "002-tilted-gravity"])
def test_compiled_dynamics_match_numpy_model(params: ArmParams) -> None:
    model = PlanarPCC(params)
    rng = np.random.default_rng(7)
    n, m = params.n_segments, params.n_actuators
    worst = 0.0
    for k in range(120):
        scale = (1e-9, 1e-3, 0.15, 0.5, 2.0)[k % 5]  # through the series switch (|q/2| = 0.1) and beyond
        q = rng.normal(size=n) * scale
        qd = rng.normal(size=n) * 2.0
        e = rng.normal(size=m) * (0.2 if params.actuation.kind == "segment_torque" else 30.0)
        seg = int(rng.integers(n))
        point = (seg, float(rng.uniform(0, params.lengths[seg])))
        f = rng.normal(size=2)
        ref = model.forward_dynamics(q, qd, e, f_ext=f, f_point=point)
        got = _kernel_fd(params, q, qd, e, f, point)
        worst = max(worst, np.max(np.abs(got - ref)) / np.max(np.abs(ref)))
    # two formulations in double precision; B is ill-conditioned (cond ~1e6 for 001), so solving
    # with it amplifies round-off of ~1e-16 to ~1e-11
    assert worst < 1e-10


def test_compiled_inertia_and_point_jacobian_match_numpy_model() -> None:
    params = arm_002()
    model = PlanarPCC(params)
    seg, _, _ = pack_model(params)
    rng = np.random.default_rng(3)
    n = params.n_segments
    for _ in range(30):
        q = rng.normal(size=n) * 0.8
        qd = rng.normal(size=n)
        b = np.empty((n, n))
        kern.mass_matrix(q, seg, b)
        # same sums in another order: round-off only
        np.testing.assert_allclose(b, model.inertia(q), rtol=1e-12, atol=1e-15)
        k = int(rng.integers(n))
        s = float(rng.uniform(0, params.lengths[k]))
        pos, vel, jac = np.empty(2), np.empty(2), np.empty((2, n))
        kern.point_state(q, qd, seg, k, s, pos, vel, jac)
        np.testing.assert_allclose(pos, model.point(q, k, s), atol=1e-14)  # [m], lengths ~0.1 m
        np.testing.assert_allclose(jac, model.jacobian(q, k, s), atol=1e-14)
        np.testing.assert_allclose(vel, jac @ qd, atol=1e-14)


def test_dynamics_smooth_across_series_switch() -> None:
    """sin(x)/x switches to its series at |x| = 0.1: both sides must agree to round-off."""
    for x in (0.1, -0.1):
        below = kern.sinc3(np.nextafter(x, 0.0), np.sin(np.nextafter(x, 0.0)), np.cos(np.nextafter(x, 0.0)))
        above = kern.sinc3(x, np.sin(x), np.cos(x))
        # closed forms lose ~6 eps / x^2 ~ 1e-13 to cancellation at x = 0.1; the series is exact there
        np.testing.assert_allclose(below, above, rtol=1e-12, atol=1e-13)
    params = arm_001()
    qd = np.full(5, 0.3)
    e = np.full(5, 0.1)
    a0 = _kernel_fd(params, np.zeros(5), qd, e)
    a1 = _kernel_fd(params, np.full(5, 1e-12), qd, e)
    # q -> 0: the dynamics are smooth, a 1e-12 rad change moves qdd by ~1e-12 relative, not NaN
    np.testing.assert_allclose(a1, a0, rtol=1e-9)


def test_jacobian_matches_central_differences() -> None:
    params = arm_002().replace(actuation_gamma=[0.05, 0.1, 0.2])
    seg, act, glob = pack_model(params)
    pulses, walls, contacts = pack_external([], params).arrays
    n, m = params.n_segments, params.n_actuators
    rng = np.random.default_rng(11)
    y = np.concatenate([rng.normal(size=n) * 0.3, rng.normal(size=n), rng.uniform(5, 20, m), rng.uniform(5, 20, m)])
    ucmd = rng.uniform(0, 30, m)
    ny = y.size
    jac = np.empty((ny, ny))
    kern.full_jacobian(y, seg, act, glob, pulses, walls, contacts, np.zeros(0), ucmd, np.zeros(n), jac)
    ref = np.empty((ny, ny))
    f1, f2 = np.empty(ny), np.empty(ny)
    for k in range(ny):
        h = 1e-6 * max(1.0, abs(y[k]))
        yp, ym = y.copy(), y.copy()
        yp[k] += h
        ym[k] -= h
        kern.rhs_eval(yp, seg, act, glob, pulses, walls, contacts, np.zeros(0), ucmd, np.zeros(n), f1)
        kern.rhs_eval(ym, seg, act, glob, pulses, walls, contacts, np.zeros(0), ucmd, np.zeros(n), f2)
        ref[:, k] = (f1 - f2) / (2 * h)
    # forward differences (step 1.5e-8) in the kernel vs central differences (step 1e-6) here:
    # both are accurate to ~1e-7 of the column's size
    scale = np.maximum(np.max(np.abs(ref), axis=0), 1e-3)
    assert np.max(np.abs(jac - ref) / scale) < 1e-5


# ----------------------------------------------------------------------------- accuracy
def _numpy_reference(params: ArmParams, t_u, u, t_out, rtol=1e-10, atol=1e-12) -> np.ndarray:
    """scipy Radau on a plain per-call numpy right-hand side, restarted at every command change."""
    model = PlanarPCC(params)
    n, m = params.n_segments, params.n_actuators
    gain, gamma = params.actuation.gain, params.actuation.gamma

    def rhs(t, y, uc):
        q, qd, x1, x2 = y[:n], y[n:2 * n], y[2 * n:2 * n + m], y[2 * n + m:]
        return np.concatenate([qd, model.forward_dynamics(q, qd, gain * x2), (uc - x1) / gamma, (x1 - x2) / gamma])

    y = np.concatenate([np.zeros(2 * n), u[0], u[0]])
    edges = list(t_u) + [t_out[-1]]
    out = np.empty((t_out.size, y.size))
    for k in range(len(t_u)):
        ta, tb = edges[k], edges[k + 1]
        sel = (t_out >= ta) & ((t_out < tb) | (k == len(t_u) - 1))
        sol = solve_ivp(rhs, (ta, tb), y, method="Radau", rtol=rtol, atol=atol, dense_output=True, args=(u[k],))
        out[sel] = sol.sol(t_out[sel]).T
        y = sol.y[:, -1]
    return out


def test_matches_scipy_radau_on_numpy_model() -> None:
    params = arm_001()
    t_u = np.array([0.0, 0.1, 0.55])
    u = np.array([np.zeros(5), [600.0, 300.0, 900.0, 450.0, 700.0], [200.0, 800.0, 100.0, 900.0, 0.0]])
    t_out = np.linspace(0.0, 1.2, 601)
    ref = _numpy_reference(params, t_u, u, t_out)
    n = params.n_segments
    res = simulate(params, t_u, u, t_end=1.2, t_out=t_out)
    q_scale = np.max(np.abs(ref[:, :n]))
    # default rtol = 1e-6: the global error of the order-4 method stays within a few rtol of |q|
    assert np.max(np.abs(res.q - ref[:, :n])) < 5e-6 * q_scale
    tight = simulate(params, t_u, u, t_end=1.2, t_out=t_out, rtol=1e-9, atol=1e-11)
    # tight tolerances: agreement to ~1e-8 of |q|, limited by the reference's own error (~1e-10)
    assert np.max(np.abs(tight.q - ref[:, :n])) < 1e-8 * q_scale
    qd_scale = np.max(np.abs(ref[:, n:2 * n]))
    assert np.max(np.abs(tight.qd - ref[:, n:2 * n])) < 1e-7 * qd_scale
    # accelerations are evaluated from the model at the output states: compare with the numpy model;
    # solving with B (condition number ~1e6) turns the formulations' round-off into ~1e-10 of max|qdd|
    qdd_ref = PlanarPCC(params).forward_dynamics(tight.q, tight.qd, tight.effort)
    np.testing.assert_allclose(tight.qdd, qdd_ref, rtol=1e-8, atol=1e-9 * np.max(np.abs(qdd_ref)))


def test_radau_method_agrees_with_rodas4() -> None:
    params = arm_001()
    t_u, u = step_commands(600.0, t_step=0.2, duration=1.0, rate_hz=50.0)
    a = simulate(params, t_u, u, rtol=1e-9, atol=1e-11)
    b = simulate(params, t_u, u, rtol=1e-9, atol=1e-11, method="radau")
    assert a.stats["method"] == "rodas4" and b.stats["method"] == "radau"
    # two integrators at rtol 1e-9: both within ~1e-8 of |q| ~ 0.2 rad of the exact solution
    np.testing.assert_allclose(a.q, b.q, atol=5e-9)


def test_energy_conserved_without_damping() -> None:
    params = ArmParams(
        n_segments=3, lengths=0.2, masses=0.1, stiffness=0.05, damping=0.0,
        actuation=Actuation(kind="segment_torque", gain=[1.0] * 3, gamma=[0.0] * 3), gravity=(0.0, -9.81),
    )
    res = simulate(params, [0.0], np.zeros((1, 3)), t_end=5.0, q0=[0.4, -0.3, 0.5], rtol=1e-9, atol=1e-11,
                   output_rate_hz=200.0)
    kinetic, elastic, grav = PlanarPCC(params).energy(res.q, res.qd)
    energy = kinetic + elastic + grav
    assert np.ptp(kinetic) > 0.1 * np.max(np.abs(energy))  # it really swings (energy moves around)
    # the brief's bound: relative drift < 1e-6 over 5 s (measured ~1e-8 at rtol 1e-9)
    assert np.max(np.abs(energy - energy[0])) / np.max(np.abs(energy)) < 1e-6


def test_steady_state_of_all_actuator_step() -> None:
    params = arm_001()
    t_u, u = step_commands(600.0, t_step=0.5, duration=10.0)  # 001's 66.7 Hz controller clock
    res = simulate(params, t_u, u)
    expected = params.actuation.gain * 600.0 / params.stiffness  # level plane: K q = alpha u
    # 9.5 s after the step the slowest mode (about -2.4 1/s with the gamma = 0.25 actuator) has
    # decayed to ~1e-11; Rodas4's steps keep the exact equilibrium as a fixed point
    np.testing.assert_allclose(res.q[-1], expected, rtol=1e-8)
    np.testing.assert_allclose(res.effort[-1], params.actuation.gain * 600.0, rtol=1e-10)
    np.testing.assert_allclose(res.qd[-1], 0.0, atol=1e-9)


def _linear_one_segment(params: ArmParams, t: np.ndarray, t_step: float, u0: float) -> np.ndarray:
    """Exact response of the linearised one-segment arm (B0 = mu L^2 / 16) with its double pole."""
    b0 = params.masses[0] * params.lengths[0] ** 2 / 16.0  # B(0): mass at L/4 lever (chord middle)
    k, d = params.stiffness[0], params.damping[0]
    g, a = params.actuation.gamma[0], params.actuation.gain[0]
    amat = np.array([[0.0, 1.0, 0.0, 0.0], [-k / b0, -d / b0, 0.0, a / b0],
                     [0.0, 0.0, -1 / g, 0.0], [0.0, 0.0, 1 / g, -1 / g]])
    bvec = np.array([0.0, 0.0, u0 / g, 0.0])
    xss = -np.linalg.solve(amat, bvec)
    out = np.zeros(t.size)
    for i, ti in enumerate(t):
        if ti > t_step:
            out[i] = (xss - expm(amat * (ti - t_step)) @ xss)[0]
    return out


def test_single_segment_step_matches_linear_closed_form() -> None:
    params = _one_segment(gamma=0.1)
    t_step = 0.1234  # between output samples: the hold must switch exactly there
    u0 = 1.0  # 0.16e-3 N m: q_ss = 2.9e-4 rad
    res = simulate(params, [0.0, t_step], [[0.0], [u0]], t_end=2.0, rtol=1e-10, atol=1e-14)
    ref = _linear_one_segment(params, res.t, t_step, u0)
    # the nonlinearity is O(q^2) ~ 1e-7 relative on the inertial terms, which carry ~1e-3 of the
    # response here (the arm is damping-dominated), so ~1e-10; integration error at rtol 1e-10 ~1e-10
    assert np.max(np.abs(res.q[:, 0] - ref)) < 1e-8 * np.max(np.abs(ref))


def test_single_segment_unfiltered_step_is_overdamped_second_order() -> None:
    """gamma = 0: the torque jumps; q follows (e/k)(1 + (r2 e^{r1 t} - r1 e^{r2 t})/(r1 - r2))."""
    params = _one_segment(gamma=0.0)
    b0 = params.masses[0] * params.lengths[0] ** 2 / 16.0
    k, d = params.stiffness[0], params.damping[0]
    disc = np.sqrt(d * d - 4 * b0 * k)
    r1, r2 = (-d + disc) / (2 * b0), (-d - disc) / (2 * b0)  # about -5.3 and -1.3e4 1/s: stiff
    t_step = 0.05
    res = simulate(params, [0.0, t_step], [[0.0], [1.0]], t_end=1.0, rtol=1e-9, atol=1e-14)
    tau = res.t - t_step
    e = params.actuation.gain[0]
    ref = np.where(tau >= 0, e / k * (1 + (r2 * np.exp(r1 * tau) - r1 * np.exp(r2 * tau)) / (r1 - r2)), 0.0)
    # relative 1e-8: integration error at rtol 1e-9 plus the O(q^2) nonlinearity at q ~ 3e-4 rad,
    # which enters only through the (small) inertial terms (measured ~2e-10)
    assert np.max(np.abs(res.q[:, 0] - ref)) < 1e-8 * np.max(ref)


# ----------------------------------------------------------------------------- commands and timing
def test_zero_order_hold_switches_exactly_at_command_samples() -> None:
    params = arm_001().replace(actuation_gamma=[0.0] * 5)  # pass-through: effort = gain * held command
    t_u, u = random_steps(duration=0.5, rate_hz=66.7, hold_s=0.06, low=-500, high=500, m=5, seed=2)
    changes = t_u[1:][np.any(np.diff(u, axis=0) != 0, axis=1)]
    t_out = np.sort(np.concatenate([changes, changes - 1e-9, np.linspace(0, 0.5, 101)]))
    t_out = np.unique(t_out[(t_out >= 0) & (t_out <= 0.5)])
    res = simulate(params, t_u, u, t_end=0.5, t_out=t_out)
    idx = np.searchsorted(t_u, t_out, side="right") - 1
    np.testing.assert_array_equal(res.u, u[idx])
    np.testing.assert_array_equal(res.effort, params.actuation.gain * u[idx])  # exact: no integration
    np.testing.assert_array_equal(res.tau_act, res.effort)  # segment torques
    np.testing.assert_array_equal(res.filter_state[:, :, 1], u[idx])


def test_filter_states_match_exact_double_pole_with_dead_time() -> None:
    gamma = np.array([0.1, 0.25, 0.1, 0.05, 0.1])
    dead = np.array([0.0, 0.02, 0.05, 0.013, 0.1])
    params = arm_001().replace(actuation_gamma=gamma, actuation_dead_time=dead)
    t_u, u = random_steps(duration=1.0, rate_hz=66.7, hold_s=0.15, low=0, high=900, m=5, seed=4)
    res = simulate(params, t_u, u, rtol=1e-9, atol=1e-12)
    x = filter_commands(res.t, t_u, u, gamma, dead)  # closed-form matrix exponential, event by event
    # the filter states are integrated at rtol 1e-9: errors ~1e-9 of the 900-tick range
    np.testing.assert_allclose(res.filter_state[:, :, 1], x, atol=1e-6)
    np.testing.assert_allclose(res.effort, params.actuation.gain * x, atol=1e-6 * 0.25e-3)


def test_dead_time_shifts_the_response_exactly() -> None:
    params = arm_001()
    t_u = np.array([0.0, 0.2])
    u = np.array([np.zeros(5), np.full(5, 600.0)])
    plain = simulate(params, t_u, u, t_end=2.0)
    delayed = simulate(params.replace(actuation_dead_time=0.05), t_u, u, t_end=2.0)
    shift = 50  # 0.05 s at 1 kHz
    np.testing.assert_array_equal(delayed.q[:250], 0.0)  # nothing moves before 0.2 + 0.05 s
    # the integrator restarts at every break with the same step sequence, so the delayed run is the
    # same computation shifted in time (up to round-off of t), except in plain's final landing step
    diff = np.abs(delayed.q[shift:1900] - plain.q[:1900 - shift])
    assert np.max(diff) < 1e-12


def test_continuing_from_a_saved_state_matches_one_run() -> None:
    params = arm_001()
    t_u = np.array([0.0, 0.2, 0.7])
    u = np.array([np.zeros(5), np.full(5, 600.0), np.full(5, 200.0)])
    whole = simulate(params, t_u, u, t_end=1.0, rtol=1e-9, atol=1e-11)
    first = simulate(params, t_u[:2], u[:2], t_end=0.45, rtol=1e-9, atol=1e-11)
    second = simulate(params, [0.45, 0.7], u[1:], t_end=1.0, q0=first.q[-1], qd0=first.qd[-1],
                      filter0=first.filter_state[-1], rtol=1e-9, atol=1e-11)
    # two step sequences at rtol 1e-9: the same solution to ~1e-9 of |q| ~ 0.27 rad
    np.testing.assert_allclose(second.q, whole.q[450:], atol=2e-9)
    np.testing.assert_allclose(second.filter_state, whole.filter_state[450:], rtol=1e-8, atol=1e-6)


def test_batch_equals_single_runs() -> None:
    base = arm_001()
    rng = np.random.default_rng(5)
    plist = [base.replace(stiffness=base.stiffness * rng.uniform(0.7, 1.3),
                          damping=base.damping * rng.uniform(0.7, 1.3),
                          actuation_gain=base.actuation.gain * rng.uniform(0.7, 1.3, 5)) for _ in range(4)]
    t_u, u = step_commands(600.0, t_step=0.1, duration=0.6)
    singles = [simulate(p, t_u, u) for p in plist]
    for n_workers in (1, 2):
        batch = simulate_batch(plist, t_u, u, n_workers=n_workers)
        for a, b in zip(singles, batch):
            np.testing.assert_array_equal(a.q, b.q)  # same code, same numbers
            np.testing.assert_array_equal(a.qdd, b.qdd)
            assert a.stats == b.stats
    per_run_u = np.stack([u * s for s in (0.5, 1.0, 1.5, 2.0)])
    batch = simulate_batch(plist, t_u, per_run_u, n_workers=2)
    for p, uu, b in zip(plist, per_run_u, batch):
        np.testing.assert_array_equal(simulate(p, t_u, uu).q, b.q)


# ----------------------------------------------------------------------------- contact
def test_point_force_gives_static_deflection() -> None:
    params = arm_001()
    f = np.array([0.0, 0.05])  # [N] at the tip, upwards
    tip = (4, float(params.lengths[4]))
    res = simulate(params, [0.0], np.zeros((1, 5)), t_end=10.0,
                   external=[PointForcePulse(*tip, t_start=0.1, t_end=np.inf, force=f)])
    q = res.q[-1]
    jac = PlanarPCC(params).jacobian(q, *tip)
    # statics K q = J(q)^T f (level plane, no actuation); residual decays as exp(-5 t): ~1e-20 at 10 s
    np.testing.assert_allclose(params.stiffness * q, jac.T @ f, rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(res.tau_ext[-1], jac.T @ f, rtol=1e-12)
    np.testing.assert_array_equal(res.contact_force[res.t < 0.1], 0.0)
    np.testing.assert_array_equal(res.contact_force[res.t >= 0.1][:, 0], np.tile(f, (np.sum(res.t >= 0.1), 1)))


def test_force_pulse_ends_and_the_arm_returns() -> None:
    params = arm_001()
    res = simulate(params, [0.0], np.zeros((1, 5)), t_end=8.0,
                   external=[PointForcePulse(2, 0.03, t_start=0.2, t_end=1.0, force=(0.1, 0.2))])
    assert np.max(np.abs(res.q)) > 1e-3  # the pulse moved the arm
    np.testing.assert_allclose(res.q[-1], 0.0, atol=1e-9)  # 7 s after: decayed by exp(-5 * 7)
    on = (res.t >= 0.2) & (res.t < 1.0)
    assert np.all(res.contact_force[on, 0, 1] == 0.2) and np.all(res.contact_force[~on] == 0.0)


def test_wall_stops_the_tip() -> None:
    params = arm_001()
    t_u, u = step_commands(600.0, t_step=0.1, duration=6.0)  # the gamma = 0.25 s tail is ~1e-9 at 6 s
    free = simulate(params, t_u, u)
    tip = (4, float(params.lengths[4]))
    y_free = free.point(*tip)[-1, 1]  # ~0.154 m
    wall = Wall(point=(0.0, 0.12), normal=(0.0, -1.0), stiffness=2000.0, damping=1.0)
    res = simulate(params, t_u, u, external=[wall])
    depth = wall.penetration(res.point(*tip))
    assert y_free > 0.15 and np.max(depth) < 1e-3  # stopped 3 cm short, within 1 mm of the surface
    # at rest the penalty force is stiffness * depth along the normal (damping sees no velocity)
    np.testing.assert_allclose(res.contact_force[-1, 0], [0.0, -2000.0 * depth[-1]], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(res.contact_force[depth < 0], 0.0)  # no force when clear of the wall
    # statics with contact: K q = tau_act + J^T f
    np.testing.assert_allclose(params.stiffness * res.q[-1], res.tau_act[-1] + res.tau_ext[-1], atol=1e-7)


def test_contact_forces_keep_the_order_of_the_models() -> None:
    params = arm_001()
    wall = Wall(point=(0.0, -0.05), normal=(0.0, 1.0), stiffness=500.0, contacts=((2, 0.03), (4, 0.063)))
    pulse = PointForcePulse(1, 0.02, 0.0, 0.3, (0.0, 0.01))
    res = simulate(params, [0.0], np.zeros((1, 5)), t_end=0.5, external=[wall, pulse])
    assert res.contact_force.shape == (res.t.size, 3, 2)
    assert [lab.split()[0] for lab in res.contact_labels] == ["wall", "wall", "pulse"]
    on = res.t < 0.3
    np.testing.assert_array_equal(res.contact_force[on, 2], np.tile([0.0, 0.01], (np.sum(on), 1)))
    np.testing.assert_array_equal(res.contact_force[:, :2], 0.0)  # the wall is 5 cm below the arm


def test_callable_force_takes_the_radau_path_and_matches_a_pulse() -> None:
    params = arm_001()
    t_u, u = step_commands(300.0, t_step=0.1, duration=0.8)
    f = (0.02, -0.03)

    def force(t: float, q: np.ndarray, qd: np.ndarray) -> list[tuple[int, float, tuple[float, float]]]:
        return [(3, 0.05, f)]

    a = simulate(params, t_u, u, external=[force], rtol=1e-9, atol=1e-11)
    b = simulate(params, t_u, u, external=[PointForcePulse(3, 0.05, -np.inf, np.inf, f)], rtol=1e-9, atol=1e-11)
    assert a.stats["method"] == "radau" and b.stats["method"] == "rodas4"
    np.testing.assert_allclose(a.q, b.q, atol=5e-9)  # two integrators at rtol 1e-9, |q| ~ 0.1 rad
    np.testing.assert_allclose(a.tau_ext, b.tau_ext, atol=1e-9)
    assert a.contact_force.shape == (a.t.size, 0, 2)  # callables count in tau_ext only


def test_tendon_arm_under_gravity_settles_to_statics() -> None:
    params = arm_002()
    res = simulate(params, [0.0, 0.1], [[0.0, 0.0, 0.0], [30.0, 20.0, 10.0]], t_end=7.0)
    model = PlanarPCC(params)
    q = res.q[-1]
    resid = params.stiffness * q + model.gravity(q) - model.actuation(q, res.effort[-1])
    # the slowest mode (about -2.7 +- 10j 1/s) decays from ~6 N m of unbalanced gravity torque to
    # ~4e-8 N m by 7 s; the integrator keeps the exact equilibrium as its fixed point
    assert np.max(np.abs(resid)) < 1e-6
    np.testing.assert_allclose(res.tau_act[-1], model.actuation(q, res.effort[-1]), rtol=1e-12)


# ----------------------------------------------------------------------------- results and errors
def test_result_shapes_frames_and_experiment() -> None:
    params = arm_001()
    t_u, u = step_commands(300.0, t_step=0.1, duration=0.5)
    res = simulate(params, t_u, u, output_rate_hz=200.0)
    assert res.t.shape == (101,) and res.q.shape == (101, 5) and res.filter_state.shape == (101, 5, 2)
    assert res.contact_force.shape == (101, 0, 2)
    frames = res.frames()
    np.testing.assert_allclose(frames, PlanarPCC(params).frames(res.q), atol=1e-15)
    np.testing.assert_allclose(res.point(4, 0.063), frames[:, -1, :2, 2], atol=1e-15)
    with pytest.raises(ValueError):
        res.q[0, 0] = 1.0  # read-only results
    exp = res.to_experiment("step_300")
    np.testing.assert_array_equal(exp.q, res.q)
    assert exp.command_unit == "tick"


def test_command_helpers() -> None:
    t_u, u = step_commands([100.0, 200.0], t_step=0.5, duration=4.0, rate_hz=66.7, m=2)
    assert t_u[0] == 0.0 and t_u[-1] == 4.0 and np.all(np.diff(t_u) > 0)
    k = int(np.argmax(u[:, 0] > 0))
    assert t_u[k] >= 0.5 > t_u[k - 1]  # the first controller tick at or after t_step
    np.testing.assert_array_equal(u[k:], np.tile([100.0, 200.0], (t_u.size - k, 1)))
    np.testing.assert_array_equal(u[:k], 0.0)
    t_a, a = random_steps(2.0, 100.0, 0.25, low=-1.0, high=[1.0, 5.0], m=2, seed=9)
    t_b, b = random_steps(2.0, 100.0, 0.25, low=-1.0, high=[1.0, 5.0], m=2, seed=9)
    np.testing.assert_array_equal(a, b)  # seeded
    assert np.all(a >= -1.0) and np.all(a[:, 0] < 1.0) and np.all(a[:, 1] < 5.0)
    levels = np.unique(a[:, 0])
    assert levels.size == 9  # 2 s held 0.25 s at a time (samples at 0 .. 2 s: 9 levels)


def test_invalid_inputs_raise_clear_errors() -> None:
    params = arm_001()
    t_u, u = step_commands(300.0, duration=1.0)
    with pytest.raises(ShapeError, match="one column per actuator"):
        simulate(params, t_u, u[:, :3])
    with pytest.raises(DataError, match="strictly increasing"):
        simulate(params, t_u[::-1], u)
    with pytest.raises(DataError, match="must lie in"):
        simulate(params, t_u, u, t_out=[0.0, 2.0])
    with pytest.raises(ParameterError, match="mass"):
        simulate(params.replace(masses=[0.034, 0.0, 0.034, 0.034, 0.034]), t_u, u)
    with pytest.raises(ParameterError, match="method"):
        simulate(params, t_u, u, method="euler")
    with pytest.raises(ParameterError, match="method='radau'"):
        simulate(params, t_u, u, external=[lambda t, q, qd: []], method="rodas4")
    with pytest.raises(ParameterError, match="beyond the end of segment"):
        simulate(params, t_u, u, external=[PointForcePulse(1, 0.2, 0.0, 1.0, (0.0, 1.0))])
    with pytest.raises(ParameterError, match="does not exist"):
        simulate(params, t_u, u, external=[Wall((0, 0.1), (0, -1), 100.0, contacts=((7, 0.0),))])
    with pytest.raises(ParameterError, match="zero vector"):
        Wall(point=(0, 0), normal=(0, 0), stiffness=10.0)
    with pytest.raises(ParameterError, match="t_start < t_end"):
        PointForcePulse(0, 0.01, 1.0, 1.0, (0.0, 1.0))
    with pytest.raises(ShapeError, match="one shape"):
        simulate_batch([params, arm_002()], t_u, u)


def test_states_only_output_matches_the_full_run():
    # derived=False skips only the output-time model evaluations: the states must be bit-identical
    from sysid.model.params import arm_001
    from sysid.simulate.integrator import simulate, simulate_batch, step_commands

    p = arm_001()
    t_u, u = step_commands(300.0, duration=1.0)
    full = simulate(p, t_u, u)
    light = simulate(p, t_u, u, derived=False)
    np.testing.assert_array_equal(light.q, full.q)
    np.testing.assert_array_equal(light.qd, full.qd)
    np.testing.assert_array_equal(light.filter_state, full.filter_state)
    assert np.all(np.isnan(light.qdd)) and np.all(np.isnan(light.tau_act))
    batch = simulate_batch([p, p.replace(stiffness=0.7)], t_u, u, derived=False, n_workers=2)
    np.testing.assert_array_equal(batch[0].q, full.q)
