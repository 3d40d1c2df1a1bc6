"""The sampled closed loop against one continuous simulation, and 001's two closed-loop experiments."""

from __future__ import annotations

import numpy as np
import pytest

from sysid.control.closed_loop import (
    L2_001,
    ForceContactSensor,
    curvature_tracking,
    simulate_closed_loop,
    surface_following,
    tracking_l2,
)
from sysid.control.controllers import SurfaceTask
from sysid.errors import ParameterError
from sysid.model.params import arm_001
from sysid.simulate.integrator import simulate

T = 0.015  # [s]


class _Schedule:
    """An open-loop 'controller' replaying a fixed command sequence, one row per period."""

    def __init__(self, u: np.ndarray) -> None:
        self.u = u
        self.k = 0
        self.T = T

    def __call__(self, t: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        out = self.u[self.k]
        self.k += 1
        return out


@pytest.mark.parametrize("dead_time", [0.0, 0.02])
def test_periods_chain_into_one_continuous_simulation(dead_time):
    """Filter states and the arm's state carry over: K restarted periods equal one run of K periods."""
    plant = arm_001().replace(actuation_dead_time=[dead_time, 0.0, dead_time, 0.01, 0.0])
    rng = np.random.default_rng(1)
    n_per = 80
    u = rng.uniform(-600.0, 600.0, (n_per, 5))
    res = simulate_closed_loop(plant, _Schedule(u), n_per * T, rtol=1e-9, atol=1e-11)
    t_u = np.arange(n_per) * T
    ref = simulate(plant, t_u, u, n_per * T, t_out=res.t, rtol=1e-9, atol=1e-11)
    # both integrate the same ODE with the same breaks to rtol 1e-9: agreement to ~1e-8 rad
    np.testing.assert_allclose(res.q, ref.q, atol=2e-8)
    np.testing.assert_allclose(res.qd, ref.qd, atol=2e-6)  # qd ~ 1 rad/s scale, same relative accuracy
    np.testing.assert_allclose(res.effort, ref.effort, rtol=1e-7, atol=1e-12)
    np.testing.assert_array_equal(res.u, u)


def test_noise_and_bad_settings():
    plant = arm_001()
    sched = _Schedule(np.zeros((10, 5)))
    with pytest.raises(ParameterError, match="seed"):
        simulate_closed_loop(plant, sched, 10 * T, q_noise_rad=1e-3)
    with pytest.raises(ParameterError, match="period"):
        simulate_closed_loop(plant, lambda t, q, qd: np.zeros(5), 0.1)
    res = simulate_closed_loop(plant, _Schedule(np.zeros((10, 5))), 10 * T, q_noise_rad=1e-3, seed=4)
    # at rest with zero commands the plant stays at zero; what the controller read is the noise
    assert np.all(res.q == 0)
    assert 0.5e-3 < np.std(res.q_measured) < 1.5e-3  # 50 samples of N(0, 1 mrad): std within +-50 %


def test_tracking_l2_closed_form():
    t = np.arange(11) * 0.1
    q = np.zeros((11, 5))
    e = np.array([0.1, -0.2, 0.0, 0.3, 0.1])
    assert tracking_l2(t, q, q + e) == pytest.approx(float(np.linalg.norm(e)), rel=1e-15)
    # a sinusoid of amplitude a in every segment over whole periods: RMS = a sqrt(n/2)
    t = np.linspace(0.0, 3.0, 3001)[:-1]
    ref = 0.1 * np.sin(2 * np.pi * t / 3.0)[:, None] * np.ones(5)
    assert tracking_l2(t, np.zeros_like(ref), ref) == pytest.approx(0.1 * np.sqrt(5 / 2), rel=1e-12)


@pytest.fixture(scope="module")
def mismatched_tracking():
    """Eq. (12) with a model whose stiffness is 15 % low and gains 5 % high (the plant is 001's arm)."""
    truth = arm_001()
    model = truth.replace(stiffness=0.85 * truth.stiffness, damping=1.1 * truth.damping,
                          actuation_gain=1.05 * truth.actuation.gain)
    return curvature_tracking(truth, model, (0.0, 0.08, 0.3), duration_s=6.0)


def test_integral_action_reduces_the_tracking_error(mismatched_tracking):
    runs = mismatched_tracking
    l2 = [r.l2_error_rad for r in runs]
    assert l2[0] > l2[1] > l2[2]
    # the model mismatch leaves an offset the integral removes: the mean error of the second period
    # (3-6 s) shrinks with I_q
    offsets = []
    for r in runs:
        late = r.result.t >= 3.0
        offsets.append(float(np.abs(np.mean(r.reference[late] - r.result.q[late], axis=0)).max()))
    assert offsets[0] > offsets[1] > offsets[2]
    assert [r.published_l2_rad for r in runs] == [L2_001[0.0], L2_001[0.08], L2_001[0.3]]


def test_tracking_with_an_exact_model_leaves_only_the_filter_lag():
    """Plant = model: for a linear arm (constant B, C) eq. (12) through the filter F gives
    (B s^2 + D s + K) q = F (B s^2 + D s + K) qr, so q = F qr and the error is (1 - F) qr exactly;
    F is the 5T double pole of eq. (16) times half a period of zero-order hold."""
    truth = arm_001()
    run = curvature_tracking(truth, truth, (0.0,), duration_s=9.0)[0]
    w = 2 * np.pi / 3  # eq. (15)'s frequency [rad/s]
    f = 1.0 / (5 * T * 1j * w + 1) ** 2 * np.exp(-1j * w * T / 2)
    predicted = np.pi / 24 * abs(1 - f) * np.sqrt(5 / 2)  # RMS of the 5-vector sinusoidal error
    late = run.result.t >= 3.0  # after the start-up transient
    measured = tracking_l2(run.result.t[late], run.result.q[late], run.reference[late])
    # what the linear argument leaves out is the variation of B(q) q'' and C q' along the motion:
    # inertial torques are ~3 % of the elastic ones here (B ~ 4e-3 kg m^2, qr'' ~ 0.57 rad/s^2,
    # against k qr ~ 0.07 N m), and only their variation matters, so 2 % bounds it
    assert measured == pytest.approx(predicted, rel=0.02)


def test_surface_following_reaches_the_target():
    truth = arm_001()
    model = truth.replace(stiffness=0.95 * truth.stiffness, damping=1.05 * truth.damping,
                          actuation_gain=1.02 * truth.actuation.gain)
    task = SurfaceTask()
    run = surface_following(truth, model, task, duration_s=10.0, damping=2.0)
    assert run.contact_time_s is not None and run.contact_time_s > 0
    assert run.phase[0] == "approach" and run.phase[-1] == "slide"
    # Algorithm 1's tolerance along the surface (epsilon = 5 mm) is met at the end
    assert abs(run.final_along_error_m) < task.epsilon
    # the tip stays pressed into the compliant wall: depth = force / (300 N/m) > 0
    assert run.final_penetration_m > 0
    assert run.final_contact_force_N == pytest.approx(300.0 * run.final_penetration_m, rel=0.05)  # friction, damping


def test_force_contact_sensor():
    s = ForceContactSensor(0.05)
    assert not s(0.0, None, None)
    s.update(np.array([0.03, 0.04]))  # |f| = 0.05: not above the threshold
    assert not s(0.0, None, None)
    s.update(np.array([0.0, 0.06]))
    assert s(0.0, None, None)
    with pytest.raises(ParameterError, match="threshold"):
        ForceContactSensor(0.0)


def test_tracking_within_the_command_range():
    """001's +-1000 tick range: every held command in range, the clipped share reported."""
    truth = arm_001()
    aged = truth.replace(stiffness=truth.stiffness * 1.25, damping=truth.damping * 1.25,
                         actuation_gain=truth.actuation.gain * 0.85)
    (run,) = curvature_tracking(aged, truth, (0.3,), duration_s=3.0, command_limits=(-1000.0, 1000.0))
    u = np.asarray(run.result.u)
    assert np.all(np.abs(u) <= 1000.0)
    # the weaker plant needs more than 1000 ticks near the crest of eq. (15): some periods clip,
    # and the share is the count of periods with a command at a limit
    at_limit = np.mean(np.any(np.abs(u) == 1000.0, axis=1))
    assert 0.0 < run.saturated_fraction == pytest.approx(at_limit, abs=1.0 / len(u))
    (free,) = curvature_tracking(aged, truth, (0.3,), duration_s=3.0)
    assert free.saturated_fraction == 0.0 and np.max(np.abs(free.result.u)) > 1000.0
