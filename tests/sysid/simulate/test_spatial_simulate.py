"""The spatial simulator: its compiled model against :class:`SpatialPCC`, its Rodas4 trajectories
against scipy's DOP853 on the same right-hand side, the actuator filter's closed form and statics."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from sysid.errors import DataError, ParameterError
from sysid.model.spatial import SpatialPCC
from sysid.model.spatial_params import SpatialActuation, SpatialArmParams, sopra_like
from sysid.simulate import spatial_kernels as kern
from sysid.simulate.spatial import (
    KnownLoad,
    pack_spatial,
    simulate_spatial,
    simulate_spatial_batch,
    spatial_accelerations,
)
from sysid.simulate.spatial_kernels import accelerations


def arm(kind: str = "chamber", mass_model: str = "chord_midpoint", n: int = 2, gamma: float = 0.03) -> SpatialArmParams:
    if kind == "chamber":
        act = SpatialActuation.chambers(n, 3, radius_m=0.011, area_m2=4e-5, gain=1e5, gamma=gamma)
    elif kind == "tendon":
        act = SpatialActuation(kind="tendon", segment=(1, n, n), angle_rad=[0.3, 2.0, 4.0], gain=1.0, gamma=gamma,
                               radius_m=[0.02, 0.015, 0.02])
    else:
        act = SpatialActuation(kind="segment_torque", segment=tuple(range(1, n + 1)), angle_rad=0.7, gain=1.0,
                               gamma=gamma)
    return SpatialArmParams(
        n_segments=n, lengths=[0.1, 0.08, 0.12][:n], chamber_distance=[0.012, 0.01, 0.015][:n],
        masses=[0.12, 0.09, 0.07][:n], bending_stiffness=0.3, elongation_stiffness=600.0, bending_damping=0.01,
        elongation_damping=2.0, actuation=act, gravity=(9.81, 0.0, 0.0), mass_model=mass_model, quadrature_points=3,
    )


@pytest.mark.parametrize("kind", ["chamber", "tendon", "segment_torque"])
@pytest.mark.parametrize("mass_model", ["chord_midpoint", "distributed"])
def test_compiled_accelerations_equal_the_numpy_model(kind, mass_model):
    p = arm(kind, mass_model, n=3)
    model = SpatialPCC(p)
    rng = np.random.default_rng(5)
    q = np.empty((3, 3))
    q[:, :2] = rng.normal(size=(3, 2)) * p.chamber_distance[:, None]
    q[:, 2] = rng.normal(size=3) * 0.004
    q = q.reshape(-1)
    qd = rng.normal(size=9) * 0.05
    e = rng.uniform(-1, 3, size=model.m) * (1e4 if kind == "chamber" else 1.0)
    force = np.array([0.1, 0.2, -0.3])
    got = spatial_accelerations(p, q, qd, e, (1, 0.5, force))
    ref = model.forward_dynamics(q, qd, e, f_ext=force, f_point=(1, 0.5))
    # two implementations of the same exact formulas: round-off of an ill-conditioned B only
    np.testing.assert_allclose(got, ref, atol=1e-9 * np.abs(ref).max())


def _reference(p: SpatialArmParams, t_u, u, t_out, load: KnownLoad) -> np.ndarray:
    """scipy DOP853 at tight tolerance (the arm is not stiff at these parameters), interval by interval.

    It integrates the same right-hand side (the compiled accelerations, checked against the numpy
    model above, plus the double-pole filters) with an independent integrator, so the comparison
    tests the Rodas4 stepping, the breaks, the filters and the continuous extension.
    """
    pk = pack_spatial(p)
    args = [pk[k] for k in ("geo", "kd", "glob", "pts", "wmat", "mu", "amat", "rho", "route")]
    lpts = np.array([[float(load.segment), load.s]])
    nq, m = p.n_q, p.n_actuators
    gain, gamma = p.actuation.gain, p.actuation.gamma
    brk = np.unique(np.concatenate([t_u, load.t, [t_out[-1]]]))
    y = np.zeros(2 * nq + 2 * m)
    y[2 * nq:] = np.tile(u[0], 2)
    out = []
    for a, b in zip(brk[:-1], brk[1:]):
        uc = u[np.searchsorted(t_u, a, side="right") - 1]
        f = np.zeros((1, 3))
        if a >= load.t[0]:
            f[0] = load.force[np.searchsorted(load.t, a, side="right") - 1]

        def rhs(_t, x, uc=uc, f=f):
            qdd = np.zeros(nq)
            accelerations(x[:nq].copy(), x[nq:2 * nq].copy(), gain * x[2 * nq + m:], f, *args, lpts, qdd)
            x1, x2 = x[2 * nq:2 * nq + m], x[2 * nq + m:]
            return np.concatenate([x[nq:2 * nq], qdd, (uc - x1) / gamma, (x1 - x2) / gamma])

        sel = t_out[(t_out >= a) & ((t_out < b) | (b == brk[-1]))]
        sol = solve_ivp(rhs, (a, b), y, method="DOP853", rtol=1e-11, atol=1e-14, dense_output=True)
        out.append(sol.sol(sel).T)
        y = sol.y[:, -1]
    return np.concatenate(out)[:, :nq]


def test_trajectory_matches_scipy_dop853_on_the_same_right_hand_side():
    p = arm("chamber", n=2)
    t_u = np.array([0.0, 0.01, 0.05])
    u = np.zeros((3, 6))
    u[1] = [0.3, 0.0, 0.1, 0.0, 0.2, 0.0]  # bar
    u[2] = [0.0, 0.2, 0.0, 0.3, 0.0, 0.1]
    load = KnownLoad(segment=1, s=1.0, t=[0.03, 0.12], force=[[0.0, 0.2, -0.1], [0.0, 0.0, 0.0]])
    t_out = np.linspace(0.0, 0.2, 41)
    res = simulate_spatial(p, t_u, u, 0.2, t_out=t_out, loads=[load], rtol=1e-8, atol=1e-12)
    ref = _reference(p, t_u, u, t_out, load)
    # both integrators at tight tolerance: differences of ~1e-7 of the motion's size
    np.testing.assert_allclose(res.q, ref, atol=1e-5 * np.abs(ref).max())
    assert np.abs(ref).max() > 1e-4  # it moved


@pytest.mark.parametrize("dead", [0.0, 0.03])
def test_effort_follows_the_double_pole_closed_form_after_the_dead_time(dead):
    gamma = 0.05
    p = arm("segment_torque", n=1, gamma=gamma).replace(actuation_gain=[0.02], actuation_dead_time=[dead])
    t_out = np.linspace(0.0, 0.5, 51)
    res = simulate_spatial(p, [0.0, 0.1], [[0.0], [1.0]], 0.5, t_out=t_out, rtol=1e-9)
    tau = np.clip(t_out - 0.1 - dead, 0.0, None) / gamma
    expected = 0.02 * (1.0 - (1.0 + tau) * np.exp(-tau))  # unit step through gain / (gamma s + 1)^2
    np.testing.assert_allclose(res.effort[:, 0], expected, atol=1e-9)  # rtol 1e-9 of an effort of 0.02
    np.testing.assert_allclose(res.u[:, 0], (t_out >= 0.1).astype(float))  # commands as issued


def test_settles_at_the_static_equilibrium_under_pressure_gravity_and_a_load():
    p = arm("chamber", n=2).replace(bending_damping=0.05, elongation_damping=5.0)
    u = np.array([[0.4, 0.0, 0.1, 0.2, 0.0, 0.0]])
    load = KnownLoad(segment=1, s=0.5, t=[0.0], force=[[0.0, 0.3, 0.1]])
    res = simulate_spatial(p, [0.0], u, 6.0, output_rate_hz=10.0, loads=[load])
    q = res.q[-1]
    model = SpatialPCC(p)
    eff = p.actuation.gain * u[0]
    residual = (model.actuation(q, eff) + model.external_force(q, load.force[0], 1, 0.5)
                - model.gravity(q) - model.stiffness_force(q))
    scale = np.abs(model.stiffness_force(q)).max()
    # after 6 s (> 10 time constants of the slowest mode) the static balance holds to ~1e-4
    assert np.abs(residual).max() < 1e-3 * scale
    assert np.abs(res.qd[-1]).max() < 1e-4


def test_hanging_arm_at_rest_stays_at_rest_when_gravity_is_balanced():
    # straight, hanging along +x under gravity: only the elongation responds; it settles at m g / k_e sums
    p = sopra_like(1).replace(bending_damping=0.05, elongation_damping=3.0, mass_model="end")
    res = simulate_spatial(p, [0.0], np.zeros((1, 3)), 3.0, output_rate_hz=10.0)
    np.testing.assert_allclose(res.q[-1, :2], 0.0, atol=1e-12)  # no bending by symmetry
    np.testing.assert_allclose(res.q[-1, 2], 0.12 * 9.81 / 600.0, rtol=1e-4)  # dL = m g / k_e


def test_bad_input_raises_one_line_errors():
    p = arm("chamber", n=2)
    with pytest.raises(DataError, match="shape"):
        simulate_spatial(p, [0.0, 1.0], np.zeros((2, 5)), 1.0)
    with pytest.raises(DataError, match="increasing"):
        simulate_spatial(p, [0.0, 0.0], np.zeros((2, 6)), 1.0)
    with pytest.raises(ParameterError, match="arc fraction"):
        KnownLoad(segment=0, s=2.0, t=[0.0], force=[[0, 0, 0]])
    with pytest.raises(ParameterError, match="load.segment"):
        simulate_spatial(p, [0.0], np.zeros((1, 6)), 0.1, loads=[KnownLoad(segment=5, s=0.5, t=[0.0],
                                                                             force=[[0, 0, 0]])])


@pytest.mark.parametrize("local", [True, False])
def test_difference_jacobian_matches_central_differences_of_the_accelerations(local):
    # both Jacobian paths ("local": only the perturbed segment's terms recomputed) against central
    # differences of the compiled accelerations, taken here column by column
    p = arm("tendon", n=3)
    pk = pack_spatial(p)
    args = [pk[k] for k in ("geo", "kd", "glob", "pts", "wmat", "mu", "amat", "rho", "route")]
    nq, m = p.n_q, p.n_actuators
    rng = np.random.default_rng(11)
    y = np.zeros(2 * nq + 2 * m)
    y[:nq] = (rng.normal(size=(3, 3)) * np.c_[p.chamber_distance, p.chamber_distance, [0.004] * 3]).reshape(-1)
    y[nq:2 * nq] = rng.normal(size=nq) * 0.05
    y[2 * nq:] = rng.uniform(0.5, 2.0, size=2 * m)
    ucur = np.ones(m)
    lpts, fl = np.array([[1.0, 0.5]]), np.array([[0.1, 0.2, -0.3]])
    ws = kern.workspace(3, pk["mu"].shape[0], pk["pts"].shape[0])
    aq, av, ax = np.zeros((nq, nq)), np.zeros((nq, nq)), np.zeros((nq, m))
    kern.jacobian(y, ucur, fl, *args, lpts, pk["act"], ws, np.zeros((nq, nq)), np.zeros(nq), np.zeros((nq, nq)),
                  np.zeros((nq, m)), np.zeros(m), np.zeros(nq), aq, av, ax, local)
    eff = p.actuation.gain * y[2 * nq + m:]

    def acc(q):
        out = np.zeros(nq)
        accelerations(q, y[nq:2 * nq].copy(), eff, fl, *args, lpts, out)
        return out

    ref = np.zeros((nq, nq))
    for b in range(nq):
        h = 1e-5 * (p.chamber_distance[b // 3] if b % 3 < 2 else p.lengths[b // 3])
        e = np.zeros(nq)
        e[b] = h
        ref[:, b] = (acc(y[:nq] + e) - acc(y[:nq] - e)) / (2 * h)
    # forward differences at step ~1.5e-8 of the scale: error ~sqrt(eps) of the column size
    np.testing.assert_allclose(aq, ref, atol=1e-5 * np.abs(ref).max())


def test_lagged_jacobian_and_batch_match_the_scipy_reference():
    p = arm("chamber", n=2)
    t_u = np.array([0.0, 0.01, 0.05])
    u = np.zeros((3, 6))
    u[1] = [0.3, 0.0, 0.1, 0.0, 0.2, 0.0]  # bar
    u[2] = [0.0, 0.2, 0.0, 0.3, 0.0, 0.1]
    load = KnownLoad(segment=1, s=1.0, t=[0.03, 0.12], force=[[0.0, 0.2, -0.1], [0.0, 0.0, 0.0]])
    t_out = np.linspace(0.0, 0.2, 41)
    ref = _reference(p, t_u, u, t_out, load)
    lag = simulate_spatial(p, t_u, u, 0.2, t_out=t_out, loads=[load], rtol=1e-8, atol=1e-12, jacobian_every=4)
    # a Jacobian kept over 4 steps lowers Rodas4's order, but the step control still holds rtol 1e-8
    np.testing.assert_allclose(lag.q, ref, atol=1e-5 * np.abs(ref).max())
    p2 = p.replace(masses=p.masses * 1.3)
    batch = simulate_spatial_batch([p, p2], t_u, [u, 0.5 * u], 0.2, t_out=t_out, loads=[load], rtol=1e-8,
                                   atol=1e-12, workers=2)
    np.testing.assert_allclose(batch[0].q, ref, atol=1e-5 * np.abs(ref).max())  # as the single run above
    ref2 = _reference(p2, t_u, 0.5 * u, t_out, load)
    np.testing.assert_allclose(batch[1].q, ref2, atol=1e-5 * np.abs(ref2).max())  # its own arm and commands
    with pytest.raises(ParameterError, match="jacobian_every"):
        simulate_spatial(p, t_u, u, 0.2, jacobian_every=0)
    with pytest.raises(ParameterError, match="jacobian"):
        simulate_spatial(p, t_u, u, 0.2, jacobian="exact")
