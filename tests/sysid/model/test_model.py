"""PlanarPCC dynamics against physical properties, finite differences and hand-derived closed forms."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sysid.errors import ParameterError, ShapeError
from sysid.model.kinematics import SERIES_THRESHOLD, chord_midpoints
from sysid.model.params import Actuation, ArmParams, arm_001, arm_002
from sysid.model.planar import PlanarPCC


def torque_arm(n: int = 3, gravity=(3.0, -9.81), masses=None) -> ArmParams:
    """A non-uniform segment-torque arm under an oblique gravity (exercises every term)."""
    return ArmParams(
        n_segments=n,
        lengths=np.linspace(0.05, 0.09, n),
        masses=np.linspace(0.02, 0.05, n) if masses is None else masses,
        stiffness=np.linspace(0.4, 0.9, n),
        damping=np.linspace(0.05, 0.12, n),
        actuation=Actuation(kind="segment_torque", gain=np.ones(n), gamma=np.zeros(n)),
        gravity=gravity,
    )


ARMS = {"001": arm_001(), "002": arm_002(), "oblique": torque_arm()}

curvature = st.one_of(
    st.just(0.0),
    st.floats(-1e-7, 1e-7),
    st.floats(2 * SERIES_THRESHOLD - 1e-6, 2 * SERIES_THRESHOLD + 1e-6),
    st.floats(-3.0, 3.0),
)


def fd(fun, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """Central-difference derivative of ``fun`` along each coordinate of ``x``, stacked last."""
    cols = []
    for j in range(x.shape[-1]):
        dx = np.zeros_like(x)
        dx[j] = h
        cols.append((fun(x + dx) - fun(x - dx)) / (2 * h))
    return np.stack(cols, axis=-1)


def random_state(model: PlanarPCC, seed: int, scale: float = 1.0):
    rng = np.random.default_rng(seed)
    return (rng.uniform(-scale, scale, model.n), rng.uniform(-2, 2, model.n), rng.uniform(-1, 1, model.m))


# ---------------------------------------------------------------------- inertia
@pytest.mark.parametrize("name", ["001", "002"])
@settings(max_examples=30, deadline=None)
@given(data=st.data())
def test_inertia_is_symmetric_positive_definite(name, data):
    model = PlanarPCC(ARMS[name])
    q = np.array(data.draw(st.lists(curvature, min_size=model.n, max_size=model.n)))
    b = model.inertia(q)
    np.testing.assert_array_equal(b, b.T)  # symmetrised on purpose: exactly symmetric
    np.linalg.cholesky(b)  # raises unless positive definite
    assert np.linalg.eigvalsh(b).min() > 0.0


@pytest.mark.parametrize("name", list(ARMS))
def test_inertia_equals_mass_weighted_midpoint_jacobians_by_finite_differences(name):
    params = ARMS[name]
    model = PlanarPCC(params)
    for seed in range(3):
        q, _, _ = random_state(model, seed, scale=2.0)
        jac = fd(lambda x: chord_midpoints(x, params.lengths), q)  # (n, 2, n)
        want = np.einsum("i,iaj,iak->jk", params.masses, jac, jac)
        # FD Jacobian error ~1e-10 m/rad against entries ~0.1 m/rad: 1e-8 relative on B
        np.testing.assert_allclose(model.inertia(q), want, rtol=0, atol=1e-8 * np.abs(want).max())
        per = model.inertia_per_mass(q)
        np.testing.assert_allclose(np.einsum("i,ijk->jk", params.masses, per), model.inertia(q), rtol=1e-13,
                                   atol=1e-17)


def test_inertia_at_straight_configuration_is_lever_arm_closed_form():
    # hand derivation at q = 0: mass i (middle of segment i, at x_i) moves sideways by
    # (x_i - x_j) dq_j for j < i (segment j bends about its middle) and by L_i dq_i / 4 for j = i
    # (the chord midpoint moves half as far as the segment end, L q / 2).  So B_jk = sum mu_i l_ij l_ik.
    params = torque_arm(n=4, gravity=None)
    x_mid = np.cumsum(params.lengths) - params.lengths / 2
    lever = np.zeros((4, 4))
    for i in range(4):
        lever[i, :i] = x_mid[i] - x_mid[:i]
        lever[i, i] = params.lengths[i] / 4
    want = np.einsum("i,ij,ik->jk", params.masses, lever, lever)
    np.testing.assert_allclose(PlanarPCC(params).inertia(np.zeros(4)), want, rtol=1e-14)


@pytest.mark.parametrize("name", list(ARMS))
def test_inertia_derivative_matches_finite_differences(name):
    model = PlanarPCC(ARMS[name])
    q, _, _ = random_state(model, 7, scale=2.0)
    want = fd(model.inertia, q)
    # B is smooth with entries ~1e-3 kg m^2; FD error (h^2 and eps/h) ~1e-12 of that
    np.testing.assert_allclose(model.inertia_derivative(q), want, rtol=0, atol=1e-8 * np.abs(want).max())


# ---------------------------------------------------------------------- Coriolis
@pytest.mark.parametrize("name", list(ARMS))
def test_bdot_minus_two_c_is_skew_symmetric(name):
    model = PlanarPCC(ARMS[name])
    for seed in range(4):
        q, qd, _ = random_state(model, seed, scale=2.0)
        h = 1e-6
        bdot = (model.inertia(q + h * qd) - model.inertia(q - h * qd)) / (2 * h)
        s = bdot - 2 * model.coriolis(q, qd)
        # bdot by central differences: relative error ~1e-9 (h^2 and eps/h terms)
        np.testing.assert_allclose(s + s.T, 0.0, atol=1e-8 * np.abs(bdot).max())


@pytest.mark.parametrize("name", list(ARMS))
def test_coriolis_equals_christoffel_symbols_of_finite_difference_inertia(name):
    model = PlanarPCC(ARMS[name])
    q, qd, _ = random_state(model, 11, scale=2.0)
    db = fd(model.inertia, q)  # [j, k, l] = dB_jk/dq_l
    want = 0.5 * (np.einsum("jkl,l->jk", db, qd) + np.einsum("jlk,l->jk", db, qd) - np.einsum("klj,l->jk", db, qd))
    got = model.coriolis(q, qd)
    # FD of B: ~1e-9 relative; C ~ dB * |qd|
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-8 * np.abs(want).max())
    # C qd without forming C: same maths, another route (rounding only)
    np.testing.assert_allclose(model.coriolis_force(q, qd), got @ qd, rtol=1e-12, atol=1e-15)


# ---------------------------------------------------------------------- gravity
@pytest.mark.parametrize("name", ["002", "oblique"])
def test_gravity_is_gradient_of_potential(name):
    model = PlanarPCC(ARMS[name])
    for seed in range(3):
        q, _, _ = random_state(model, seed, scale=2.0)
        want = fd(lambda x: model.energy(x, np.zeros(model.n))[2], q)
        g = model.gravity(q)
        # potential ~1 J at most; FD error ~1e-10 of |G|
        np.testing.assert_allclose(g, want, rtol=0, atol=1e-8 * np.abs(want).max())
        np.testing.assert_allclose(model.gravity_per_mass(q) @ model.params.masses, g, rtol=1e-13, atol=1e-15)
        jac = model.gravity_jacobian(q)
        np.testing.assert_allclose(jac, fd(model.gravity, q), rtol=0, atol=1e-7 * np.abs(jac).max())
        # the Hessian of a potential is symmetric: analytic entries agree to rounding
        np.testing.assert_allclose(jac, jac.T, rtol=0, atol=1e-13 * np.abs(jac).max())


def test_gravity_vanishes_on_a_level_plane():
    model = PlanarPCC(arm_001())
    np.testing.assert_array_equal(model.gravity(np.full(5, 0.3)), 0.0)


@pytest.mark.parametrize(("gravity", "hand"), [
    # arm horizontal, gravity along -y: U = mu g L (1 - cos q) / (2 q)
    ((0.0, -9.81), lambda q, m, L: m * 9.81 * L / 2 * (q * np.sin(q) - (1 - np.cos(q))) / q**2),
    # arm pointing up (+x), gravity along -x: U = mu g L sin(q) / (2 q)
    ((-9.81, 0.0), lambda q, m, L: m * 9.81 * L / 2 * (q * np.cos(q) - np.sin(q)) / q**2),
])
def test_single_segment_gravity_torque_by_hand(gravity, hand):
    params = torque_arm(n=1, gravity=gravity)
    model = PlanarPCC(params)
    for q in (0.8, -1.9, 2.7):
        # same trigonometry, arranged differently: rounding only
        assert model.gravity(np.array([q]))[0] == pytest.approx(hand(q, params.masses[0], params.lengths[0]),
                                                               rel=1e-13)


# ---------------------------------------------------------------------- statics and dynamics
def test_single_segment_statics_q_equals_tau_over_k_and_tip_is_eq1():
    params = torque_arm(n=1, gravity=None)
    model = PlanarPCC(params)
    k, length = params.stiffness[0], params.lengths[0]
    for tau in (0.3, -0.05, 1.1):
        q = np.array([tau / k])
        # at rest in equilibrium the acceleration is rounding of K q - tau ~ 1e-16 N m over B ~ 1e-5
        np.testing.assert_allclose(model.forward_dynamics(q, np.zeros(1), [tau]), 0.0, atol=1e-9)
        off = model.forward_dynamics(q + 0.01, np.zeros(1), [tau])
        assert off[0] < 0  # displaced beyond equilibrium it springs back
        qs = q[0]
        tip = [length * np.sin(qs) / qs, length * (1 - np.cos(qs)) / qs]
        np.testing.assert_allclose(model.tip(q), tip, rtol=1e-14)


@pytest.mark.parametrize("name", list(ARMS))
def test_power_balance_along_the_dynamics(name):
    # d/dt kinetic = qd . (A(q, e) + J^T f - D qd - G - K q): the C qd term does no work because
    # dB/dt - 2C is skew.  The derivative along (qd, qdd) is taken by central differences.
    model = PlanarPCC(ARMS[name])
    q, qd, e = random_state(model, 5, scale=1.5)
    f, point = np.array([0.2, -0.4]), (model.n - 1, 0.5 * model.params.lengths[-1])
    qdd = model.forward_dynamics(q, qd, e, f_ext=f, f_point=point)
    h = 1e-2 / np.abs(qdd).max()  # these light arms accelerate at ~1e6 rad/s^2: scale the step

    def kinetic(sign):
        return model.energy(q + sign * h * qd, qd + sign * h * qdd)[0]

    de_dt = (kinetic(1) - kinetic(-1)) / (2 * h)
    terms = [model.actuation(q, e), model.external_torque(q, f, *point), -model.damping_torque(qd),
             -model.gravity(q), -model.stiffness_torque(q)]
    want = sum(qd @ t for t in terms)
    scale = sum(np.abs(qd) @ np.abs(t) for t in terms)
    # truncation ~(1e-2)^2 of the cubic term and rounding eps T/h: measured ~1e-11 of the power scale
    assert de_dt == pytest.approx(want, abs=1e-8 * scale)
    # total energy: elastic and gravitational rates are qd . (K q) and qd . G (G = dU/dq)
    def total(sign):
        return sum(model.energy(q + sign * h * qd, qd + sign * h * qdd))

    de_total = (total(1) - total(-1)) / (2 * h)
    # rounding of the ~1 J elastic energy over the tiny step: eps * 1 J / h ~ 1e-6 W
    assert de_total == pytest.approx(want + qd @ (model.gravity(q) + model.stiffness_torque(q)),
                                     abs=1e-5 * scale)


@pytest.mark.parametrize("name", list(ARMS))
def test_inverse_dynamics_inverts_forward_dynamics(name):
    model = PlanarPCC(ARMS[name])
    q, qd, e = random_state(model, 9, scale=2.0)
    f, point = np.array([-0.3, 0.1]), (1, 0.02)
    qdd = model.forward_dynamics(q, qd, e, f_ext=f, f_point=point)
    tau = model.inverse_dynamics(q, qd, qdd, f_ext=f, f_point=point)
    # one solve with cond(B) <~ 1e4: rounding ~1e-12 of the torques
    np.testing.assert_allclose(tau, model.actuation(q, e), rtol=0, atol=1e-9 * max(1.0, np.abs(tau).max()))


def test_external_torque_is_virtual_work_of_the_force():
    model = PlanarPCC(ARMS["oblique"])
    q, _, _ = random_state(model, 3, scale=2.0)
    force = np.array([0.7, -1.3])
    want = fd(lambda x: model.point(x, 1, 0.03) @ force, q)
    # FD of a position ~0.1 m: error ~1e-10 N m
    np.testing.assert_allclose(model.external_torque(q, force, 1, 0.03), want, atol=1e-9)
    np.testing.assert_allclose(model.tip(q), model.point(q, 2, model.params.lengths[-1]), rtol=0, atol=0)


def test_energy_and_momentum_are_consistent_with_inertia():
    model = PlanarPCC(ARMS["002"])
    q, qd, _ = random_state(model, 4)
    b = model.inertia(q)
    kinetic, elastic, _ = model.energy(q, qd)
    # two routes (mass velocities vs B): rounding only
    assert kinetic == pytest.approx(0.5 * qd @ b @ qd, rel=1e-13)
    assert elastic == pytest.approx(0.5 * np.sum(model.params.stiffness * q**2), rel=1e-15)
    np.testing.assert_allclose(model.momentum(q, qd), b @ qd, rtol=1e-14)


# ---------------------------------------------------------------------- linearisation
def test_linearisation_of_level_arm_at_rest_is_closed_form():
    params = arm_001()
    model = PlanarPCC(params)
    a, bm = model.linearize(np.zeros(5))
    b0 = model.inertia(np.zeros(5))
    n = 5
    want_a = np.block([[np.zeros((n, n)), np.eye(n)],
                       [-np.linalg.solve(b0, params.K()), -np.linalg.solve(b0, params.D())]])
    want_b = np.vstack([np.zeros((n, n)), np.linalg.solve(b0, np.eye(n))])
    np.testing.assert_allclose(a, want_a, rtol=1e-12, atol=1e-12 * np.abs(want_a).max())
    np.testing.assert_allclose(bm, want_b, rtol=1e-12, atol=1e-12 * np.abs(want_b).max())


@pytest.mark.parametrize("name", list(ARMS))
def test_linearisation_matches_finite_differences_of_forward_dynamics(name):
    model = PlanarPCC(ARMS[name])
    n = model.n
    q0, _, e0 = random_state(model, 13, scale=1.0)  # not an equilibrium: the dB/dq qdd term matters
    a, bm = model.linearize(q0, e0)

    def f(x, e):
        return np.concatenate([x[n:], model.forward_dynamics(x[:n], x[n:], e)])

    x0 = np.concatenate([q0, np.zeros(n)])
    a_fd = fd(lambda x: f(x, e0), x0)
    b_fd = fd(lambda e: f(x0, e), e0)
    # FD of accelerations up to ~1e5 rad/s^2 (stiff 002 arm): truncation + rounding ~1e-7 relative
    np.testing.assert_allclose(a, a_fd, rtol=0, atol=1e-5 * np.abs(a).max())
    np.testing.assert_allclose(bm, b_fd, rtol=0, atol=1e-5 * np.abs(bm).max())


# ---------------------------------------------------------------------- smoothness
def test_dynamics_terms_continuous_across_series_threshold():
    model = PlanarPCC(ARMS["oblique"])
    at = np.array([2 * SERIES_THRESHOLD, -0.4, -2 * SERIES_THRESHOLD])
    below = at.copy()
    below[[0, 2]] = [np.nextafter(at[0], 0.0), np.nextafter(at[2], 0.0)]
    qd = np.array([0.5, -1.0, 2.0])
    for fun in (model.inertia, model.gravity, model.inertia_derivative, model.gravity_jacobian,
                lambda q: model.coriolis(q, qd), lambda q: model.linearize(q)[0]):
        lo, hi = fun(below), fun(at)
        # values and first derivatives (dB/dq, dG/dq) from both branches agree to ~1e-14 relative
        np.testing.assert_allclose(lo, hi, rtol=1e-12, atol=1e-12 * np.abs(hi).max())


def test_dynamics_terms_smooth_through_zero():
    model = PlanarPCC(ARMS["oblique"])
    zero = np.zeros(3)
    for j in range(3):
        for fun, dfun in ((model.inertia, model.inertia_derivative), (model.gravity, model.gravity_jacobian)):
            d0 = dfun(zero)[..., j]
            for delta in (1e-6, -1e-6, 1e-12):
                dq = np.zeros(3)
                dq[j] = delta
                # first-order Taylor about q = 0 with the analytic derivative: remainder ~ delta^2 |f''|
                np.testing.assert_allclose(fun(dq), fun(zero) + delta * d0, rtol=0,
                                           atol=1e-10 * np.abs(fun(zero)).max() + 1e-18)


# ---------------------------------------------------------------------- API details
def test_batches_broadcast_and_match_single_samples():
    model = PlanarPCC(ARMS["002"])
    rng = np.random.default_rng(21)
    q = rng.uniform(-1, 1, (4, 3, 6))
    qd = rng.uniform(-1, 1, (4, 3, 6))
    e = rng.uniform(-5, 5, (4, 3, 3))
    out = model.forward_dynamics(q, qd, e)
    assert out.shape == (4, 3, 6)
    for idx in np.ndindex(4, 3):
        # batched and single solves take different code paths: rounding of cond(B) * eps
        np.testing.assert_allclose(out[idx], model.forward_dynamics(q[idx], qd[idx], e[idx]), rtol=1e-10,
                                   atol=1e-10 * np.abs(out).max())
    assert model.coriolis(q, qd).shape == (4, 3, 6, 6)
    assert model.inertia_per_mass(q).shape == (4, 3, 6, 6, 6)
    assert model.frames(q).shape == (4, 3, 7, 3, 3)
    assert model.linearize(q[0])[1].shape == (3, 12, 3)
    # one effort vector for a batch of states
    assert model.actuation(q, e[0, 0]).shape == (4, 3, 6)


def test_segment_torque_actuation_is_identity():
    model = PlanarPCC(arm_001())
    e = np.array([0.1, -0.2, 0.3, 0.0, 0.5])
    np.testing.assert_array_equal(model.actuation(np.ones(5), e), e)
    np.testing.assert_array_equal(model.actuation_per_actuator(np.ones(5), e), np.diag(e))
    # a batch of configurations with one effort vector broadcasts to the batch
    batch = model.actuation_per_actuator(np.ones((3, 5)), e)
    assert batch.shape == (3, 5, 5)
    np.testing.assert_array_equal(batch.sum(-1), model.actuation(np.ones((3, 5)), e))


def test_bad_inputs_raise_with_the_argument_named():
    model = PlanarPCC(arm_001())
    with pytest.raises(ShapeError, match="q"):
        model.inertia(np.zeros(4))
    with pytest.raises(ShapeError, match="effort"):
        model.actuation(np.zeros(5), np.zeros(3))
    with pytest.raises(ParameterError, match="segment"):
        model.point(np.zeros(5), 5, 0.0)
    with pytest.raises(ParameterError, match="f_point"):
        model.forward_dynamics(np.zeros(5), np.zeros(5), np.zeros(5), f_point=(0, 0.0))
    with pytest.raises(ParameterError, match="params"):
        PlanarPCC({"n_segments": 5})
    massless_tip = PlanarPCC(torque_arm(masses=[0.02, 0.03, 0.0]))
    with pytest.raises(ParameterError, match="masses"):
        massless_tip.forward_dynamics(np.zeros(3), np.zeros(3), np.zeros(3))
