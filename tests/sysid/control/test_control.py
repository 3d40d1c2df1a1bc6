"""001's controllers (eqs. 12, 14, 16) against closed forms and an independent model built from eq. (1)."""

from __future__ import annotations

import numpy as np
import pytest

from sysid.control.controllers import (
    CartesianImpedanceController,
    CurvatureController,
    InputFilter,
    SurfaceTask,
    reference_001,
    world_001_to_base,
)
from sysid.errors import ParameterError
from sysid.model.params import arm_001, arm_002

T = 0.015  # [s] 001's control period


# ------------------------------------------------------------------ an independent planar PCC model
def _chord_midpoints(q: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Chord midpoints (n, 2) from 001 eq. (1) chained by hand; works on complex q (complex step)."""
    theta = 0.0 + 0.0j
    p = np.zeros(2, dtype=complex)
    out = []
    for qi, li in zip(q, lengths):
        c, s = np.cos(theta), np.sin(theta)
        rot = np.array([[c, -s], [s, c]])
        end_local = li * np.array([np.sin(qi) / qi, (1 - np.cos(qi)) / qi])
        out.append(p + rot @ (0.5 * end_local))  # the chord's middle = mean of its two end points
        p = p + rot @ end_local
        theta = theta + qi
    return np.array(out)


def _tip_direct(q: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    theta = 0.0 + 0.0j
    p = np.zeros(2, dtype=complex)
    for qi, li in zip(q, lengths):
        c, s = np.cos(theta), np.sin(theta)
        p = p + np.array([[c, -s], [s, c]]) @ (li * np.array([np.sin(qi) / qi, (1 - np.cos(qi)) / qi]))
        theta = theta + qi
    return p


def _jac_cs(fun, q: np.ndarray) -> np.ndarray:
    """Complex-step Jacobian (exact to rounding): d fun / d q, shape fun(q).shape + (n,)."""
    h = 1e-30
    cols = []
    for k in range(q.size):
        dq = q.astype(complex).copy()
        dq[k] += 1j * h
        cols.append(np.imag(fun(dq)) / h)
    return np.stack(cols, axis=-1)


def _inertia(q: np.ndarray, p) -> np.ndarray:
    jac = _jac_cs(lambda x: _chord_midpoints(x, p.lengths), q)  # (n_mass, 2, n)
    return np.einsum("i,iak,ial->kl", p.masses, jac, jac)


def _coriolis_times(q: np.ndarray, qd: np.ndarray, v: np.ndarray, p) -> np.ndarray:
    """``C(q, qd) v`` from the Christoffel symbols of B, with dB/dq by central differences."""
    n = q.size
    h = 1e-5
    db = np.empty((n, n, n))  # db[i, j, k] = dB_ij / dq_k
    for k in range(n):
        e = np.zeros(n)
        e[k] = h
        db[:, :, k] = (_inertia(q + e, p) - _inertia(q - e, p)) / (2 * h)
    gamma = 0.5 * (db + np.transpose(db, (0, 2, 1)) - np.transpose(db, (2, 0, 1)))  # c_ijk
    c = np.einsum("ijk,k->ij", gamma, qd)
    return c @ v


def _gravity(q: np.ndarray, p) -> np.ndarray:
    g = p.gravity_vector
    jac = _jac_cs(lambda x: _chord_midpoints(x, p.lengths), q)
    return -np.einsum("i,a,iak->k", p.masses, g, jac)  # dU/dq with U = -sum mu g . p_c


@pytest.fixture
def arm_g():
    """001's arm standing in gravity (so G(q) matters), with per-segment variety."""
    return arm_001().replace(gravity=(0.0, -9.81), stiffness=[0.5, 0.55, 0.6, 0.65, 0.7],
                             damping=[0.1, 0.11, 0.12, 0.13, 0.14])


# ------------------------------------------------------------------ eq. (16)
@pytest.mark.parametrize("j", range(5))
def test_input_filter_times_actuator_is_the_5T_double_pole(j):
    p = arm_001()
    filt = InputFilter(p, T)
    alpha, gamma = float(p.actuation.gain[j]), float(p.actuation.gamma[j])
    w = np.linspace(0.1, 60.0, 120)  # [rad/s], up to ~0.45 of the Nyquist rate (209 rad/s)
    h = filt.frequency_response(w)[:, j]
    # the bilinear transform maps s = j w_w, w_w = (2/T) tan(w T / 2), onto z = e^{j w T} exactly
    ww = 2.0 / T * np.tan(w * T / 2.0)
    s = 1j * ww
    plant = alpha / (gamma * s + 1) ** 2
    np.testing.assert_allclose(h * plant, 1.0 / (5 * T * s + 1) ** 2, rtol=1e-11)  # rounding only
    # at the physical frequency the cascade differs from 1/(5Ts+1)^2 only by the warping w -> w_w:
    # each of the four first-order factors changes by at most w_w/w - 1 relative
    s0 = 1j * w
    cascade = h * alpha / (gamma * s0 + 1) ** 2
    target = 1.0 / (5 * T * s0 + 1) ** 2
    bound = (ww / w) ** 4 - 1.0 + 1e-12
    assert np.all(np.abs(cascade / target - 1.0) <= bound)
    assert bound[w <= 10.0].max() < 0.01  # within the tracking band (eq. 15 at 2.1 rad/s) it is < 1 %


def test_input_filter_recursion_matches_its_transfer_function():
    p = arm_001()
    filt = InputFilter(p, T)
    w = 7.0  # [rad/s]
    k = np.arange(1200)
    x = np.sin(w * T * k)
    y = np.array([filt(np.full(5, xi)) for xi in x])
    # after 600 samples the start-up transient (poles at z = 0.818) has decayed below 1e-50
    tail = slice(600, None)
    basis = np.stack([np.sin(w * T * k[tail]), np.cos(w * T * k[tail])], axis=1)
    for j in range(5):
        coef, *_ = np.linalg.lstsq(basis, y[tail, j], rcond=None)
        gain = complex(coef[0], coef[1])  # y = Re(H) sin + Im(H) cos for x = sin
        np.testing.assert_allclose(gain, filt.frequency_response([w])[0, j], rtol=1e-9)  # least-squares rounding


def test_input_filter_starts_at_the_steady_state_of_a_torque():
    p = arm_001()
    filt = InputFilter(p, T)
    tau0 = np.array([0.01, -0.02, 0.03, 0.0, 0.05])
    filt.reset(tau0)
    for _ in range(20):
        # DC gain 1/alpha; sum(b)/sum(a) is formed from coefficients up to (gamma/5T)^2 ~ 11 times larger
        # than the result, so a few 1e-15 relative roundings grow to ~1e-13 at most
        np.testing.assert_allclose(filt(tau0), tau0 / p.actuation.gain, rtol=1e-10)


def test_input_filter_rejects_what_it_cannot_invert():
    with pytest.raises(ParameterError, match="segment_torque"):
        InputFilter(arm_002(), T)
    with pytest.raises(ParameterError, match="gain"):
        InputFilter(arm_001().replace(actuation_gain=[0.0, 1e-4, 1e-4, 1e-4, 1e-4]), T)
    with pytest.raises(ParameterError, match="control period"):
        InputFilter(arm_001(), 0.0)


# ------------------------------------------------------------------ eq. (15), eq. (12)
def test_reference_001_and_its_derivatives():
    t = np.linspace(0.0, 3.0, 301)
    q, qd, qdd = reference_001(t, 5)
    assert q.shape == (301, 5)
    np.testing.assert_allclose(q[0], np.pi / 20 - np.pi / 24)  # the trough at t = 0
    np.testing.assert_allclose(q[150], np.pi / 20 + np.pi / 24)  # the crest at half the 3 s period
    h = 1e-6
    qp, _, _ = reference_001(t + h, 5)
    qm, _, _ = reference_001(t - h, 5)
    np.testing.assert_allclose(qd, (qp - qm) / (2 * h), atol=1e-8)  # central differences: O(h^2) + rounding/h
    _, qdp, _ = reference_001(t + h, 5)
    _, qdm, _ = reference_001(t - h, 5)
    np.testing.assert_allclose(qdd, (qdp - qdm) / (2 * h), atol=1e-8)


def test_curvature_torque_is_eq12(arm_g):
    rng = np.random.default_rng(3)
    q = rng.uniform(-0.4, 0.4, 5)
    qd = rng.uniform(-1.0, 1.0, 5)
    qr, qdr, qddr = rng.uniform(-0.3, 0.3, 5), rng.uniform(-0.5, 0.5, 5), rng.uniform(-2.0, 2.0, 5)
    ctrl = CurvatureController(arm_g, integral_gain=0.3, T=T, reference=lambda t: (qr, qdr, qddr))
    expected = (arm_g.stiffness * qr + arm_g.damping * qdr + _coriolis_times(q, qd, qdr, arm_g)
                + _inertia(q, arm_g) @ qddr + _gravity(q, arm_g))
    tau = ctrl.torque(0.0, q, qd)
    # the independent C uses central differences of B (step 1e-5): error ~1e-10 relative
    np.testing.assert_allclose(tau, expected, rtol=1e-7, atol=1e-12)
    # the second call carries I_q * T * (qr - q): the rectangle-rule integral of the first error
    tau2 = ctrl.torque(T, q, qd)
    np.testing.assert_allclose(tau2 - tau, 0.3 * T * (qr - q), rtol=1e-9, atol=1e-15)


def test_curvature_controller_commands_go_through_the_filter(arm_g):
    ctrl = CurvatureController(arm_g, integral_gain=0.0, T=T)
    q0, _, _ = reference_001(0.0, 5)
    u = ctrl(0.0, q0, np.zeros(5))
    # the first command is the filter's steady state: tau / alpha
    np.testing.assert_allclose(u, ctrl.last_torque / arm_g.actuation.gain, rtol=1e-10)  # as for the DC gain above
    ctrl.reset()
    assert ctrl.last_torque is None and np.all(ctrl.integral == 0)


def test_command_limits_clip_and_stop_the_integral(arm_g):
    """An unreachable reference: the commands stay in range and the integral does not wind up."""
    far = np.full(5, 2.0)  # [rad] per segment: beyond what +-1000 ticks can hold (~0.3-0.4 rad)
    lim = CurvatureController(arm_g, integral_gain=0.3, T=T, reference=lambda t: (far, np.zeros(5), np.zeros(5)),
                              command_limits=(-1000.0, 1000.0))
    free = CurvatureController(arm_g, integral_gain=0.3, T=T, reference=lambda t: (far, np.zeros(5), np.zeros(5)))
    q, qd = np.zeros(5), np.zeros(5)
    for k in range(50):
        u = lim(k * T, q, qd)
        free(k * T, q, qd)
        assert np.all(np.abs(u) <= 1000.0)
    assert lim.n_saturated == 50 and free.n_saturated == 0
    # saturated from the first period: the integral never moved; unlimited it grew as T sum (qr - q)
    np.testing.assert_array_equal(lim.integral, 0.0)
    np.testing.assert_allclose(free.integral, 50 * T * far, rtol=1e-12)
    # in range, the limits change nothing (this arm hangs under gravity: ~1460 ticks at the base)
    near = CurvatureController(arm_g, integral_gain=0.3, T=T, command_limits=(-5000.0, 5000.0))
    ref = CurvatureController(arm_g, integral_gain=0.3, T=T)
    q0, _, _ = reference_001(0.0, 5)
    np.testing.assert_array_equal(near(0.0, q0, qd), ref(0.0, q0, qd))
    with pytest.raises(ParameterError, match="command_limits: expected finite low < high"):
        CurvatureController(arm_g, command_limits=(1000.0, -1000.0))


# ------------------------------------------------------------------ eq. (14), Algorithm 1
def test_cartesian_torque_is_eq14_in_both_phases(arm_g):
    rng = np.random.default_rng(5)
    q = rng.uniform(-0.4, 0.1, 5)
    qd = rng.uniform(-1.0, 1.0, 5)
    contact = {"on": False}
    task = SurfaceTask()
    ctrl = CartesianImpedanceController(arm_g, task, stiffness=13.0, damping=6.0, integral_gain=1.9, T=T,
                                        in_contact=lambda t, q, qd: contact["on"])
    L = arm_g.lengths
    x = np.real(_tip_direct(q.astype(complex), L))
    jac = _jac_cs(lambda v: _tip_direct(v, L), q)
    common = _coriolis_times(q, qd, qd, arm_g) + _gravity(q, arm_g) + arm_g.stiffness * q

    def eq14(xd, n_par, integral):
        return jac.T @ (13.0 * (xd - x) - 6.0 * (jac @ qd)) + common + 1.9 * (jac.T @ n_par) * integral

    # approach: x_d = x0, no integral action (n_par = 0)
    np.testing.assert_allclose(ctrl.torque(0.0, q, qd), eq14(np.asarray(task.x_inside), np.zeros(2), 0.0),
                               rtol=1e-7, atol=1e-12)  # central-difference C as above
    assert ctrl.phase == "approach"
    contact["on"] = True
    xd = np.asarray(task.x_target) - task.delta * np.asarray(task.normal)
    n_par = task.tangent
    np.testing.assert_allclose(ctrl.torque(T, q, qd), eq14(xd, n_par, 0.0), rtol=1e-7, atol=1e-12)
    assert ctrl.phase == "slide" and ctrl.contact_time == T
    integral = T * float(n_par @ (xd - x))  # the projected error of the previous sample
    np.testing.assert_allclose(ctrl.torque(2 * T, q, qd), eq14(xd, n_par, integral), rtol=1e-7, atol=1e-12)
    contact["on"] = False  # Algorithm 1 never returns to the approach
    ctrl.torque(3 * T, q, qd)
    assert ctrl.phase == "slide"


def test_surface_task_is_001s_geometry_in_the_base_frame():
    task = SurfaceTask()
    np.testing.assert_allclose(task.x_inside, world_001_to_base([0.283, 0.135]))
    np.testing.assert_allclose(task.x_target, world_001_to_base([0.220, 0.160]))
    np.testing.assert_allclose(task.normal, world_001_to_base([-1.0, 0.0]))
    assert task.delta == 0.05
    # x0 lies inside the environment, the straight arm's tip (0.315, 0) m on the free side
    assert task.penetration(np.array(task.x_inside)) > 0
    assert task.penetration(np.array([0.315, 0.0])) < 0
    assert task.along_surface_error(np.array(task.x_target)) == 0.0
    with pytest.raises(ParameterError, match="zero vector"):
        SurfaceTask(normal=(0.0, 0.0))


def test_controllers_reject_bad_settings():
    with pytest.raises(ParameterError, match="integral_gain"):
        CurvatureController(arm_001(), integral_gain=-0.1)
    with pytest.raises(ParameterError, match="segment_torque"):
        CartesianImpedanceController(arm_002())
    ctrl = CurvatureController(arm_001())
    with pytest.raises(ParameterError, match="finite"):
        ctrl.torque(0.0, np.full(5, np.nan), np.zeros(5))
